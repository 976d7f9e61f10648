//! Position estimates from a ranked shortlist, and their errors in metres.
//!
//! * top-1: the position of the best candidate;
//! * weighted: among the first `k` candidates, those within `radius` metres of the best one
//!   (the shortlist's agreeing cluster; outliers elsewhere in the city are ignored) are
//!   averaged with weights `1 / (d + ε)`, `d` the descriptor distance (squared L2).

use serde::Serialize;

/// Shortlist length used for the weighted estimate.
pub const DEFAULT_ESTIMATE_K: usize = 5;
/// Keeps a zero distance (a duplicate image) from giving an infinite weight.
const EPS: f64 = 1e-6;

/// One retrieved database image: its position and descriptor distance (lower is closer).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Candidate {
    /// UTM east in metres.
    pub east: f64,
    /// UTM north in metres.
    pub north: f64,
    /// Descriptor distance (squared L2).
    pub distance: f64,
}

/// A position estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimate {
    /// Position of the best candidate.
    pub top1: (f64, f64),
    /// Weighted mean of the agreeing candidates.
    pub weighted: (f64, f64),
    /// Number of candidates averaged (≥ 1).
    pub support: usize,
}

/// Estimates the position from a shortlist ranked best first; `None` when it is empty.
pub fn estimate(shortlist: &[Candidate], k: usize, radius_m: f64) -> Option<Estimate> {
    let best = shortlist.first()?;
    let (mut se, mut sn, mut sw, mut support) = (0.0, 0.0, 0.0, 0);
    for c in shortlist.iter().take(k.max(1)) {
        let d = ((c.east - best.east).powi(2) + (c.north - best.north).powi(2)).sqrt();
        if d <= radius_m {
            let w = 1.0 / (c.distance.max(0.0) + EPS);
            se += w * c.east;
            sn += w * c.north;
            sw += w;
            support += 1;
        }
    }
    Some(Estimate {
        top1: (best.east, best.north),
        weighted: (se / sw, sn / sw),
        support,
    })
}

/// The `p`-th percentile (0–100) with linear interpolation between order statistics, as
/// NumPy's default; `None` for no values.
pub fn percentile(values: &[f64], p: f64) -> Option<f64> {
    if values.is_empty() {
        return None;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let pos = (p / 100.0).clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    Some(v[lo] + (v[hi] - v[lo]) * (pos - lo as f64))
}

/// Localisation errors of an evaluation, in metres.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LocalizationReport {
    /// Median error of the top-1 position.
    pub top1_median_m: Option<f64>,
    /// 90th-percentile error of the top-1 position.
    pub top1_p90_m: Option<f64>,
    /// Median error of the weighted estimate.
    pub weighted_median_m: Option<f64>,
    /// 90th-percentile error of the weighted estimate.
    pub weighted_p90_m: Option<f64>,
    /// Shortlist length of the weighted estimate.
    pub weighted_k: usize,
    /// Cluster radius of the weighted estimate (the positive threshold).
    pub cluster_radius_m: f64,
}

impl LocalizationReport {
    /// Summarises the estimates against the true positions (`None` estimates are skipped).
    pub fn from_estimates(
        pairs: &[(Option<Estimate>, (f64, f64))],
        k: usize,
        radius_m: f64,
    ) -> Self {
        let err = |a: (f64, f64), b: (f64, f64)| ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
        let (mut top1, mut weighted) = (Vec::new(), Vec::new());
        for (e, truth) in pairs {
            if let Some(e) = e {
                top1.push(err(e.top1, *truth));
                weighted.push(err(e.weighted, *truth));
            }
        }
        LocalizationReport {
            top1_median_m: percentile(&top1, 50.0),
            top1_p90_m: percentile(&top1, 90.0),
            weighted_median_m: percentile(&weighted, 50.0),
            weighted_p90_m: percentile(&weighted, 90.0),
            weighted_k: k,
            cluster_radius_m: radius_m,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(east: f64, north: f64, distance: f64) -> Candidate {
        Candidate {
            east,
            north,
            distance,
        }
    }

    #[test]
    fn weighted_estimate_on_a_hand_case() {
        // Best at (0,0) d=0.5 (w≈2); (10,0) d=1.0 (w≈1) is 10 m away: kept; (500,0) is an
        // outlier beyond 25 m; (0,30) is 30 m away: out; (0,20) d=0.25 (w≈4) is the 5th,
        // beyond k = 4: ignored. Mean east = (2·0 + 1·10) / 3 = 3.333.
        let list = [
            c(0.0, 0.0, 0.5),
            c(10.0, 0.0, 1.0),
            c(500.0, 0.0, 0.1),
            c(0.0, 30.0, 0.6),
            c(0.0, 20.0, 0.25),
        ];
        let e = estimate(&list, 4, 25.0).unwrap();
        assert_eq!(e.top1, (0.0, 0.0));
        assert_eq!(e.support, 2);
        assert!((e.weighted.0 - 10.0 / 3.0).abs() < 1e-4, "{e:?}");
        assert!(e.weighted.1.abs() < 1e-9);
        // With k = 5 the (0,20) candidate joins: east 10/7, north 4·20/7.
        let e = estimate(&list, 5, 25.0).unwrap();
        assert_eq!(e.support, 3);
        assert!(
            (e.weighted.0 - 10.0 / 7.0).abs() < 1e-4 && (e.weighted.1 - 80.0 / 7.0).abs() < 1e-4
        );
        assert!(estimate(&[], 5, 25.0).is_none());
    }

    #[test]
    fn percentiles_interpolate_like_numpy() {
        let v = [4.0, 1.0, 3.0, 2.0];
        // np.percentile([1,2,3,4], 50) = 2.5, 90 → 1 + 0.9·3 = 3.7.
        assert_eq!(percentile(&v, 50.0), Some(2.5));
        assert!((percentile(&v, 90.0).unwrap() - 3.7).abs() < 1e-12);
        assert_eq!(percentile(&[7.0], 90.0), Some(7.0));
        assert_eq!(percentile(&[], 50.0), None);
    }

    #[test]
    fn report_measures_both_estimates() {
        let e = estimate(&[c(3.0, 4.0, 0.0)], 5, 25.0);
        let r = LocalizationReport::from_estimates(&[(e, (0.0, 0.0)), (None, (0.0, 0.0))], 5, 25.0);
        assert_eq!(r.top1_median_m, Some(5.0));
        assert!((r.weighted_p90_m.unwrap() - 5.0).abs() < 1e-9);
    }
}
