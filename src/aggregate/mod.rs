//! Aggregation: a backbone feature map (C×H×W local features) → one global descriptor.
//!
//! The methods follow the deep visual geo-localization benchmark (DVGB): GeM, MAC, SPoC,
//! R-MAC ([`pooling`]), NetVLAD ([`netvlad`], fitted with [`kmeans`]) and PCA
//! post-processing ([`pca`]). Every aggregator's output is L2-normalised, since the
//! index searches unit vectors.

pub mod kmeans;
pub mod netvlad;
pub mod pca;
pub mod pooling;

use std::fmt;
use std::str::FromStr;

use anyhow::{ensure, Result};
use faer::{Accum, MatMut, MatRef};
use serde::{Deserialize, Serialize};

use crate::model::FeatureMap;
pub use netvlad::{sample_local_features, NetVlad};
pub use pca::Pca;

/// Floor on a norm before dividing, as `torch.nn.functional.normalize` does.
const NORM_EPS: f32 = 1e-12;

/// Divides `v` by its L2 norm in place; a zero vector stays zero.
pub fn l2_normalize(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        let inv = 1.0 / norm.max(NORM_EPS);
        v.iter_mut().for_each(|x| *x *= inv);
    }
}

/// Row-major `lhs · rhs` through faer, on faer's global parallelism (rayon by default).
pub(crate) fn matmul(lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>) -> Vec<f32> {
    let (m, n) = (lhs.nrows(), rhs.ncols());
    let mut out = vec![0.0f32; m * n];
    if m > 0 && n > 0 {
        let dst = MatMut::from_row_major_slice_mut(&mut out, m, n);
        faer::linalg::matmul::matmul(
            dst,
            Accum::Replace,
            lhs,
            rhs,
            1.0,
            faer::get_global_parallelism(),
        );
    }
    out
}

/// Row-major `a · bᵀ` for row-major `a` (m×k) and `b` (n×k): all pairwise dot products.
pub(crate) fn matmul_abt(a: &[f32], m: usize, k: usize, b: &[f32], n: usize) -> Vec<f32> {
    matmul(
        MatRef::from_row_major_slice(a, m, k),
        MatRef::from_row_major_slice(b, n, k).transpose(),
    )
}

/// Error for a name that is not one of a fixed set (CLI flags, config files).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} '{got}': expected one of {valid}")]
pub struct ParseNameError {
    what: &'static str,
    got: String,
    valid: &'static str,
}

/// Where local features are L2-normalised around pooling. Whatever the mode, the final
/// descriptor is L2-normalised too, so `AfterPool` and `None` give the same output; both
/// are kept because they are DVGB's option names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum L2Mode {
    /// Normalise each local C-dim feature (over channels) before pooling.
    #[default]
    BeforePool,
    /// Normalise the pooled vector.
    AfterPool,
    /// No normalisation around the pooling.
    None,
}

impl L2Mode {
    /// The serde/CLI name.
    pub fn as_str(self) -> &'static str {
        match self {
            L2Mode::BeforePool => "before_pool",
            L2Mode::AfterPool => "after_pool",
            L2Mode::None => "none",
        }
    }
}

impl fmt::Display for L2Mode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for L2Mode {
    type Err = ParseNameError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        [L2Mode::BeforePool, L2Mode::AfterPool, L2Mode::None]
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| ParseNameError {
                what: "L2 mode",
                got: s.to_string(),
                valid: "before_pool, after_pool, none",
            })
    }
}

/// A ready-to-use aggregator; stored as JSON inside the descriptor database.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Aggregator {
    /// Generalised mean pooling with exponent `p`.
    Gem {
        /// The GeM exponent (3 in DVGB).
        p: f32,
        /// Normalisation around the pooling.
        l2: L2Mode,
    },
    /// Max pooling.
    Mac {
        /// Normalisation around the pooling.
        l2: L2Mode,
    },
    /// Average (sum) pooling.
    Spoc {
        /// Normalisation around the pooling.
        l2: L2Mode,
    },
    /// Regional max pooling over 3 scales.
    Rmac {
        /// Normalisation around the pooling.
        l2: L2Mode,
    },
    /// NetVLAD with fitted clusters.
    Netvlad(NetVlad),
}

/// Checks that a map has locations and channels and that its data has the stated size.
fn check_map(map: &FeatureMap) -> Result<()> {
    ensure!(
        map.channels > 0 && map.locations() > 0,
        "feature map is empty ({}×{}×{}): nothing to aggregate",
        map.channels,
        map.height,
        map.width
    );
    ensure!(
        map.data.len() == map.channels * map.locations(),
        "feature map has {} values, expected {}×{}×{}",
        map.data.len(),
        map.channels,
        map.height,
        map.width
    );
    Ok(())
}

impl Aggregator {
    /// The L2-normalised global descriptor of `map`; fails on an empty or inconsistent
    /// map, or one whose channels differ from what NetVLAD was fitted on.
    pub fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        check_map(map)?;
        Ok(match self {
            Aggregator::Gem { p, l2 } => pooling::gem(map, *p, *l2),
            Aggregator::Mac { l2 } => pooling::mac(map, *l2),
            Aggregator::Spoc { l2 } => pooling::spoc(map, *l2),
            Aggregator::Rmac { l2 } => pooling::rmac(map, *l2),
            Aggregator::Netvlad(vlad) => vlad.forward(map)?,
        })
    }

    /// Descriptor length for maps with `channels` channels (NetVLAD: its own K·C).
    pub fn output_dim(&self, channels: usize) -> usize {
        match self {
            Aggregator::Netvlad(vlad) => vlad.clusters * vlad.channels,
            _ => channels,
        }
    }

    /// A short description for logs and metrics, e.g. `gem(p=3,l2=before_pool)`.
    pub fn name(&self) -> String {
        match self {
            Aggregator::Gem { p, l2 } => format!("gem(p={p},l2={l2})"),
            Aggregator::Mac { l2 } => format!("mac(l2={l2})"),
            Aggregator::Spoc { l2 } => format!("spoc(l2={l2})"),
            Aggregator::Rmac { l2 } => format!("rmac(l2={l2})"),
            Aggregator::Netvlad(vlad) => format!("netvlad(k={})", vlad.clusters),
        }
    }
}

/// Which aggregation method the user asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AggregatorKind {
    /// GeM pooling.
    Gem,
    /// Max pooling.
    Mac,
    /// Average pooling.
    Spoc,
    /// Regional max pooling.
    Rmac,
    /// NetVLAD (needs training maps).
    Netvlad,
}

impl AggregatorKind {
    /// The serde/CLI name.
    pub fn as_str(self) -> &'static str {
        match self {
            AggregatorKind::Gem => "gem",
            AggregatorKind::Mac => "mac",
            AggregatorKind::Spoc => "spoc",
            AggregatorKind::Rmac => "rmac",
            AggregatorKind::Netvlad => "netvlad",
        }
    }
}

impl fmt::Display for AggregatorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for AggregatorKind {
    type Err = ParseNameError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        use AggregatorKind::*;
        [Gem, Mac, Spoc, Rmac, Netvlad]
            .into_iter()
            .find(|k| k.as_str() == s)
            .ok_or_else(|| ParseNameError {
                what: "aggregator",
                got: s.to_string(),
                valid: "gem, mac, spoc, rmac, netvlad",
            })
    }
}

/// What the user asks for, before fitting (NetVLAD needs data).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AggregatorSpec {
    /// The method.
    pub kind: AggregatorKind,
    /// GeM exponent (GeM only).
    pub gem_p: f32,
    /// Normalisation around pooling (pooling methods only; NetVLAD always normalises
    /// its input).
    pub l2: L2Mode,
    /// NetVLAD cluster count K.
    pub clusters: usize,
    /// k-means iterations for NetVLAD.
    pub kmeans_iters: usize,
    /// Local features sampled from the training maps for NetVLAD.
    pub sample_size: usize,
    /// Seed for sampling and k-means.
    pub seed: u64,
}

impl Default for AggregatorSpec {
    /// DVGB's defaults: GeM p=3 on normalised locals; NetVLAD 64 clusters, 100 k-means
    /// iterations on 50 000 sampled features.
    fn default() -> Self {
        AggregatorSpec {
            kind: AggregatorKind::Gem,
            gem_p: 3.0,
            l2: L2Mode::BeforePool,
            clusters: 64,
            kmeans_iters: 100,
            sample_size: 50_000,
            seed: 0,
        }
    }
}

impl AggregatorSpec {
    /// Whether [`build`](Self::build) needs training maps (NetVLAD).
    pub fn needs_training(&self) -> bool {
        self.kind == AggregatorKind::Netvlad
    }

    /// Builds the aggregator; `training_maps` are database feature maps (only read for
    /// NetVLAD, which must get at least one, all with the same channel count).
    pub fn build(&self, training_maps: &[FeatureMap]) -> Result<Aggregator> {
        let l2 = self.l2;
        Ok(match self.kind {
            AggregatorKind::Gem => {
                let p = self.gem_p;
                ensure!(
                    p.is_finite() && p > 0.0,
                    "GeM p must be finite and > 0, got {p}"
                );
                Aggregator::Gem { p, l2 }
            }
            AggregatorKind::Mac => Aggregator::Mac { l2 },
            AggregatorKind::Spoc => Aggregator::Spoc { l2 },
            AggregatorKind::Rmac => Aggregator::Rmac { l2 },
            AggregatorKind::Netvlad => {
                ensure!(
                    self.clusters >= 1,
                    "NetVLAD needs clusters >= 1, got {}",
                    self.clusters
                );
                ensure!(
                    !training_maps.is_empty(),
                    "NetVLAD needs training feature maps (database images) to fit its clusters, got none"
                );
                for map in training_maps {
                    check_map(map)?;
                    ensure!(
                        map.channels == training_maps[0].channels,
                        "NetVLAD training maps disagree on channels: {} vs {}",
                        map.channels,
                        training_maps[0].channels
                    );
                }
                let (sample, channels) =
                    sample_local_features(training_maps, self.sample_size, self.seed);
                Aggregator::Netvlad(NetVlad::fit(
                    &sample,
                    channels,
                    self.clusters,
                    self.kmeans_iters,
                    self.seed,
                )?)
            }
        })
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::rng::Rng;

    /// A random C×H×W map with values in [-1, 1).
    pub(crate) fn random_map(c: usize, h: usize, w: usize, seed: u64) -> FeatureMap {
        let mut rng = Rng::new(seed);
        let data = (0..c * h * w).map(|_| rng.range_f32(-1.0, 1.0)).collect();
        FeatureMap::new(c, h, w, data).unwrap()
    }

    pub(crate) fn assert_close(a: &[f32], b: &[f64], tol: f64) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((*x as f64 - y).abs() <= tol, "index {i}: {x} vs {y}");
        }
    }

    fn err_of<T: fmt::Debug>(r: Result<T>) -> String {
        format!("{:#}", r.unwrap_err())
    }

    #[test]
    fn l2_normalize_scales_to_unit_and_keeps_zero() {
        let mut v = [3.0, 4.0];
        l2_normalize(&mut v);
        assert_eq!(v, [0.6, 0.8]);
        let mut z = [0.0; 3];
        l2_normalize(&mut z);
        assert_eq!(z, [0.0; 3]);
    }

    #[test]
    fn names_parse_and_bad_names_list_valid_values() {
        assert_eq!("after_pool".parse::<L2Mode>().unwrap(), L2Mode::AfterPool);
        assert_eq!("none".parse::<L2Mode>().unwrap(), L2Mode::None);
        let e = "after".parse::<L2Mode>().unwrap_err().to_string();
        assert!(
            e.contains("'after'") && e.contains("before_pool, after_pool, none"),
            "{e}"
        );
        assert_eq!(
            "rmac".parse::<AggregatorKind>().unwrap(),
            AggregatorKind::Rmac
        );
        let e = "vlad".parse::<AggregatorKind>().unwrap_err().to_string();
        assert!(e.contains("'vlad'") && e.contains("netvlad"), "{e}");
    }

    #[test]
    fn aggregator_json_is_tagged_and_round_trips() {
        let a = Aggregator::Gem {
            p: 3.0,
            l2: L2Mode::BeforePool,
        };
        let json = serde_json::to_string(&a).unwrap();
        assert_eq!(json, r#"{"kind":"gem","p":3.0,"l2":"before_pool"}"#);
        assert_eq!(serde_json::from_str::<Aggregator>(&json).unwrap(), a);
        assert_eq!(a.name(), "gem(p=3,l2=before_pool)");
        let maps: Vec<_> = (0..3).map(|s| random_map(4, 3, 3, s)).collect();
        let spec = AggregatorSpec {
            kind: AggregatorKind::Netvlad,
            clusters: 2,
            sample_size: 20,
            ..Default::default()
        };
        assert!(spec.needs_training());
        let v = spec.build(&maps).unwrap();
        let json = serde_json::to_string(&v).unwrap();
        assert!(json.starts_with(r#"{"kind":"netvlad","#), "{json}");
        assert_eq!(serde_json::from_str::<Aggregator>(&json).unwrap(), v);
        assert_eq!(v.name(), "netvlad(k=2)");
        assert_eq!(v.output_dim(4), 8);
        assert_eq!(v.aggregate(&maps[0]).unwrap().len(), 8);
    }

    #[test]
    fn every_aggregator_outputs_a_unit_vector_of_output_dim() {
        let map = random_map(6, 3, 5, 9);
        for kind in ["gem", "mac", "spoc", "rmac"] {
            for l2 in [L2Mode::BeforePool, L2Mode::AfterPool, L2Mode::None] {
                let spec = AggregatorSpec {
                    kind: kind.parse().unwrap(),
                    l2,
                    ..Default::default()
                };
                assert!(!spec.needs_training());
                let a = spec.build(&[]).unwrap();
                let v = a.aggregate(&map).unwrap();
                assert_eq!(v.len(), a.output_dim(6));
                let norm: f32 = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                assert!((norm - 1.0).abs() < 1e-5, "{}: {norm}", a.name());
            }
        }
    }

    #[test]
    fn error_paths_name_their_cause() {
        let gem = |p| {
            AggregatorSpec {
                gem_p: p,
                ..Default::default()
            }
            .build(&[])
        };
        assert!(err_of(gem(0.0)).contains("GeM p must be finite and > 0, got 0"));
        assert!(err_of(gem(f32::NAN)).contains("GeM p"));
        let vlad = AggregatorSpec {
            kind: AggregatorKind::Netvlad,
            clusters: 2,
            ..Default::default()
        };
        assert!(err_of(vlad.build(&[])).contains("training feature maps"));
        let zero = AggregatorSpec {
            clusters: 0,
            ..vlad.clone()
        };
        assert!(err_of(zero.build(&[random_map(2, 2, 2, 1)])).contains("clusters >= 1"));
        let mixed = [random_map(2, 2, 2, 1), random_map(3, 2, 2, 1)];
        assert!(err_of(vlad.build(&mixed)).contains("disagree on channels"));
        let empty = FeatureMap::new(2, 0, 3, vec![]).unwrap();
        assert!(err_of(vlad.build(&[empty.clone()])).contains("empty"));
        let mac = Aggregator::Mac { l2: L2Mode::None };
        assert!(err_of(mac.aggregate(&empty)).contains("empty"));
        let bad = FeatureMap {
            channels: 2,
            height: 2,
            width: 2,
            data: vec![0.0; 3],
        };
        assert!(err_of(mac.aggregate(&bad)).contains("expected 2×2×2"));
        let fitted = vlad.build(&[random_map(2, 4, 4, 1)]).unwrap();
        assert!(err_of(fitted.aggregate(&random_map(3, 4, 4, 1))).contains("channels"));
    }
}
