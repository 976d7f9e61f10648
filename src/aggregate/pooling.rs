//! Pooling aggregators (GeM, MAC, SPoC, R-MAC) over a channel-major feature map.
//!
//! Each function expects a non-empty, consistent map ([`super::Aggregator::aggregate`]
//! checks that) and returns an L2-normalised C-dim descriptor.

use std::borrow::Cow;

use super::fc::Linear;
use super::{l2_normalize, L2Mode, NORM_EPS};
use crate::model::FeatureMap;

/// Clamp before the power in GeM, so that `x^p` is defined for non-positive `x`.
pub const GEM_EPS: f32 = 1e-6;
/// Added to region norms in R-MAC (cirtorch's `eps`).
const RMAC_EPS: f32 = 1e-6;
/// R-MAC scales L.
const RMAC_LEVELS: usize = 3;
/// Desired overlap of neighbouring R-MAC regions.
const RMAC_OVERLAP: f32 = 0.4;

/// The values to pool, channel-major: the map's own, or, for `before_pool`, a copy with
/// each location's C-dim feature L2-normalised.
fn pool_input(map: &FeatureMap, l2: L2Mode) -> Cow<'_, [f32]> {
    debug_assert!(map.locations() > 0 && map.data.len() == map.channels * map.locations());
    if l2 != L2Mode::BeforePool {
        return Cow::Borrowed(&map.data);
    }
    let hw = map.locations();
    let mut norms = vec![0.0f32; hw];
    for plane in map.data.chunks_exact(hw) {
        norms.iter_mut().zip(plane).for_each(|(n, x)| *n += x * x);
    }
    let inv: Vec<f32> = norms.iter().map(|n| 1.0 / n.sqrt().max(NORM_EPS)).collect();
    let mut out = map.data.clone();
    for plane in out.chunks_exact_mut(hw) {
        plane.iter_mut().zip(&inv).for_each(|(x, s)| *x *= s);
    }
    Cow::Owned(out)
}

/// Final step shared by all pooling methods. `after_pool` asks for the pooled vector to be
/// normalised, which the (always applied) final L2 already does.
fn finish(mut v: Vec<f32>) -> Vec<f32> {
    l2_normalize(&mut v);
    v
}

/// GeM: per channel `(mean over locations of max(x, 1e-6)^p)^(1/p)`.
pub fn gem(map: &FeatureMap, p: f32, l2: L2Mode) -> Vec<f32> {
    gem_traced(map, p, l2, None).out
}

/// Everything GeM (+FC) computed for one map, kept for the backward pass.
#[derive(Debug, Clone)]
pub struct GemTrace<'a> {
    /// The pooled values, channel-major C×L (locals normalised for `before_pool`).
    pub input: Cow<'a, [f32]>,
    /// Per channel `mean(max(x, 1e-6)^p)`.
    pub mean_pow: Vec<f64>,
    /// Per channel GeM output `mean_pow^(1/p)`.
    pub pooled: Vec<f32>,
    /// The FC layer's input: `pooled`, L2-normalised for `after_pool` (FC only).
    pub fc_in: Vec<f32>,
    /// The vector normalised last: the FC output, or `pooled` without FC.
    pub pre_norm: Vec<f32>,
    /// `max(‖pre_norm‖, 1e-12)`.
    pub norm: f32,
    /// The descriptor `pre_norm / norm`.
    pub out: Vec<f32>,
}

/// GeM, then with `fc` DVGB's `Linear` + L2 (`after_pool` normalises the pooled vector before
/// the layer, as DVGB's `Sequential(GeM, L2Norm, Flatten, Linear, L2Norm)`). The one GeM
/// forward pass that indexing, queries and training use. `fc` must fit the channels.
pub fn gem_traced<'a>(
    map: &'a FeatureMap,
    p: f32,
    l2: L2Mode,
    fc: Option<&Linear>,
) -> GemTrace<'a> {
    let x = pool_input(map, l2);
    let hw = map.locations();
    // powi is much cheaper than powf and the default p=3 is an integer.
    let int_p = (p.fract() == 0.0 && (1.0..=16.0).contains(&p)).then_some(p as i32);
    let mean_pow: Vec<f64> = x
        .chunks_exact(hw)
        .map(|plane| {
            let sum: f64 = plane
                .iter()
                .map(|&v| {
                    let v = v.max(GEM_EPS);
                    f64::from(int_p.map_or_else(|| v.powf(p), |i| v.powi(i)))
                })
                .sum();
            sum / hw as f64
        })
        .collect();
    let pooled: Vec<f32> = mean_pow.iter().map(|&m| (m as f32).powf(1.0 / p)).collect();
    let (fc_in, pre_norm) = match fc {
        Some(fc) => {
            let mut q = pooled.clone();
            if l2 == L2Mode::AfterPool {
                l2_normalize(&mut q);
            }
            let h = fc.apply(&q);
            (q, h)
        }
        None => (Vec::new(), pooled.clone()),
    };
    let norm = pre_norm
        .iter()
        .map(|v| v * v)
        .sum::<f32>()
        .sqrt()
        .max(NORM_EPS);
    let out = pre_norm.iter().map(|v| v / norm).collect();
    GemTrace {
        input: x,
        mean_pow,
        pooled,
        fc_in,
        pre_norm,
        norm,
        out,
    }
}

/// MAC: per channel maximum over locations.
pub fn mac(map: &FeatureMap, l2: L2Mode) -> Vec<f32> {
    let x = pool_input(map, l2);
    let hw = map.locations();
    finish(
        x.chunks_exact(hw)
            .map(|plane| plane.iter().copied().fold(f32::NEG_INFINITY, f32::max))
            .collect(),
    )
}

/// SPoC: per channel mean over locations.
pub fn spoc(map: &FeatureMap, l2: L2Mode) -> Vec<f32> {
    let x = pool_input(map, l2);
    let hw = map.locations();
    finish(
        x.chunks_exact(hw)
            .map(|plane| (plane.iter().map(|&v| f64::from(v)).sum::<f64>() / hw as f64) as f32)
            .collect(),
    )
}

/// A square R-MAC region: top row, left column, side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Region {
    /// First row.
    pub y: usize,
    /// First column.
    pub x: usize,
    /// Side length in cells.
    pub size: usize,
}

/// Start coordinates of `count` regions of side `wl` along an axis of length `len`, as
/// cirtorch computes them (in f32, like its torch tensors, so that floors agree).
fn region_starts(len: usize, wl: usize, count: usize) -> Vec<usize> {
    let wl2 = (wl as f32 / 2.0 - 1.0).floor();
    let b = if count == 1 {
        0.0
    } else {
        ((len - wl) as f64 / (count - 1) as f64) as f32
    };
    (0..count)
        .map(|k| ((wl2 + k as f32 * b).floor() - wl2).max(0.0) as usize)
        .map(|s| s.min(len - wl)) // never happens in exact arithmetic; guards rounding
        .collect()
}

/// The regions cirtorch's `rmac(x, L=3)` pools over for an `h`×`w` map, after the whole
/// map (which it also pools, first). Duplicated regions are kept: cirtorch sums them twice.
pub fn rmac_regions(h: usize, w: usize) -> Vec<Region> {
    let short = h.min(w);
    let long = h.max(w);
    let sf = short as f32;
    // The number of regions along the long side (steps 2..=7) whose overlap is closest
    // to 40%; the first minimum wins, as torch.min returns it.
    let mut best = (f32::INFINITY, 0usize);
    for (i, steps) in (2..=7).enumerate() {
        let b = (long - short) as f32 / (steps - 1) as f32;
        let score = ((sf * sf - sf * b) / (sf * sf) - RMAC_OVERLAP).abs();
        if score < best.0 {
            best = (score, i);
        }
    }
    let extra = best.1 + 1;
    let (wd, hd) = match h.cmp(&w) {
        std::cmp::Ordering::Less => (extra, 0),
        std::cmp::Ordering::Greater => (0, extra),
        std::cmp::Ordering::Equal => (0, 0),
    };
    let mut regions = Vec::new();
    for l in 1..=RMAC_LEVELS {
        let wl = 2 * short / (l + 1);
        if wl == 0 {
            continue;
        }
        let cols = region_starts(w, wl, l + wd);
        for &y in &region_starts(h, wl, l + hd) {
            regions.extend(cols.iter().map(|&x| Region { y, x, size: wl }));
        }
    }
    regions
}

/// R-MAC as cirtorch/DVGB's `rmac(x, L=3, eps=1e-6)`: the sum of the normalised MAC of
/// the whole map and of every region of [`rmac_regions`].
pub fn rmac(map: &FeatureMap, l2: L2Mode) -> Vec<f32> {
    let x = pool_input(map, l2);
    let (h, w) = (map.height, map.width);
    let region_mac = |y0: usize, x0: usize, rh: usize, rw: usize| -> Vec<f32> {
        let mut v: Vec<f32> = x
            .chunks_exact(h * w)
            .map(|plane| {
                (y0..y0 + rh)
                    .flat_map(|y| &plane[y * w + x0..y * w + x0 + rw])
                    .copied()
                    .fold(f32::NEG_INFINITY, f32::max)
            })
            .collect();
        let norm = v.iter().map(|a| a * a).sum::<f32>().sqrt();
        v.iter_mut().for_each(|a| *a /= norm + RMAC_EPS);
        v
    };
    let mut v = region_mac(0, 0, h, w);
    for r in rmac_regions(h, w) {
        let vt = region_mac(r.y, r.x, r.size, r.size);
        v.iter_mut().zip(&vt).for_each(|(a, b)| *a += b);
    }
    finish(v)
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

    /// Locals as f64 rows (one per location), L2-normalised for `before_pool`.
    fn locals(map: &FeatureMap, l2: L2Mode) -> Vec<Vec<f64>> {
        (0..map.locations())
            .map(|loc| {
                let v: Vec<f64> = map.local(loc).iter().map(|&x| x as f64).collect();
                let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                if l2 == L2Mode::BeforePool {
                    v.iter().map(|x| x / n).collect()
                } else {
                    v
                }
            })
            .collect()
    }

    fn unit(v: Vec<f64>) -> Vec<f64> {
        let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        v.into_iter().map(|x| x / n).collect()
    }

    const MODES: [L2Mode; 3] = [L2Mode::BeforePool, L2Mode::AfterPool, L2Mode::None];

    #[test]
    fn gem_mac_spoc_match_naive_formulas() {
        for (i, (c, h, w)) in [(5, 3, 4), (8, 1, 1), (3, 6, 2)].into_iter().enumerate() {
            let map = random_map(c, h, w, i as u64);
            for l2 in MODES {
                let xs = locals(&map, l2);
                let n = xs.len() as f64;
                for p in [3.0f32, 1.5] {
                    let want: Vec<f64> = (0..c)
                        .map(|ch| {
                            (xs.iter()
                                .map(|x| x[ch].max(1e-6).powf(p as f64))
                                .sum::<f64>()
                                / n)
                                .powf(1.0 / p as f64)
                        })
                        .collect();
                    assert_close(&gem(&map, p, l2), &unit(want), 1e-5);
                }
                let want: Vec<f64> = (0..c)
                    .map(|ch| xs.iter().map(|x| x[ch]).fold(f64::MIN, f64::max))
                    .collect();
                assert_close(&mac(&map, l2), &unit(want), 1e-6);
                let want: Vec<f64> = (0..c)
                    .map(|ch| xs.iter().map(|x| x[ch]).sum::<f64>() / n)
                    .collect();
                assert_close(&spoc(&map, l2), &unit(want), 1e-5);
            }
        }
    }

    #[test]
    fn pooling_hand_computed_2x2() {
        // Channel 0 = [1 2; 3 4], channel 1 = [0 0; 0 2]: locals (1,0) (2,0) (3,0) (4,2).
        let map = FeatureMap::new(2, 2, 2, vec![1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 0.0, 2.0]).unwrap();
        // MAC (4,2) → /√20.
        assert_close(&mac(&map, L2Mode::None), &[0.894427, 0.447214], 1e-5);
        // SPoC (2.5, 0.5) → /√6.5.
        assert_close(&spoc(&map, L2Mode::AfterPool), &[0.980581, 0.196116], 1e-5);
        // GeM p=3: ((1+8+27+64)/4)^(1/3) = 25^(1/3) = 2.924018, ((3·1e-18+8)/4)^(1/3) = 2^(1/3).
        let g = (2.924018f64, 1.259921f64);
        let n = (g.0 * g.0 + g.1 * g.1).sqrt();
        assert_close(&gem(&map, 3.0, L2Mode::None), &[g.0 / n, g.1 / n], 1e-5);
        // before_pool SPoC: locals become (1,0)×3 and (2,1)/√5 → mean (0.973607, 0.111803).
        let s = (0.973607f64, 0.111803f64);
        let n = (s.0 * s.0 + s.1 * s.1).sqrt();
        assert_close(&spoc(&map, L2Mode::BeforePool), &[s.0 / n, s.1 / n], 1e-5);
    }

    #[test]
    fn rmac_regions_hand_computed() {
        let r = |y, x, size| Region { y, x, size };
        // 3×5: steps=2 → Wd=1. l=1: side 3 at cols {0,2}; l=2: side 2, rows {0,1} ×
        // cols {0,1,3} (b=1.5); l=3: side 1, rows {0,1,2} × cols {0,1,2,4} (b=4/3).
        let mut want = vec![r(0, 0, 3), r(0, 2, 3)];
        for y in [0, 1] {
            want.extend([0, 1, 3].map(|x| r(y, x, 2)));
        }
        for y in [0, 1, 2] {
            want.extend([0, 1, 2, 4].map(|x| r(y, x, 1)));
        }
        assert_eq!(rmac_regions(3, 5), want);
        // 7×4: steps=2 → Hd=1. l=1: side 4 at rows {0,3}; l=2: side 2, rows {0,2,5}
        // (b=2.5) × cols {0,2}; l=3: side 2, rows {0,1,3,5} (b=5/3) × cols {0,1,2}.
        let mut want = vec![r(0, 0, 4), r(3, 0, 4)];
        for y in [0, 2, 5] {
            want.extend([0, 2].map(|x| r(y, x, 2)));
        }
        for y in [0, 1, 3, 5] {
            want.extend([0, 1, 2].map(|x| r(y, x, 2)));
        }
        assert_eq!(rmac_regions(7, 4), want);
        // 1×1: l=1 is the single cell; l=2,3 have side floor(2/3)=floor(2/4)=0 → skipped.
        assert_eq!(rmac_regions(1, 1), vec![r(0, 0, 1)]);
    }

    /// cirtorch's rmac written out in f64 with its own region arithmetic.
    fn naive_rmac(map: &FeatureMap, l2: L2Mode) -> Vec<f64> {
        let (c, h, w) = (map.channels, map.height, map.width);
        let xs = locals(map, l2);
        let region = |y0: usize, x0: usize, rh: usize, rw: usize| {
            let mut v = vec![f64::MIN; c];
            for y in y0..y0 + rh {
                for x in x0..x0 + rw {
                    for ch in 0..c {
                        v[ch] = v[ch].max(xs[y * w + x][ch]);
                    }
                }
            }
            let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
            v.into_iter().map(|a| a / (n + 1e-6)).collect::<Vec<_>>()
        };
        let wm = h.min(w) as f64;
        let scores: Vec<f64> = (2..=7)
            .map(|s| {
                let b = (h.max(w) as f64 - wm) / (s as f64 - 1.0);
                ((wm * wm - wm * b) / (wm * wm) - 0.4).abs()
            })
            .collect();
        let idx = (0..6).fold(0, |best, i| if scores[i] < scores[best] { i } else { best });
        let wd = if h < w { idx + 1 } else { 0 };
        let hd = if h > w { idx + 1 } else { 0 };
        let mut v = region(0, 0, h, w);
        for l in 1..=3usize {
            let wl = (2.0 * wm / (l as f64 + 1.0)).floor();
            let wl2 = (wl / 2.0 - 1.0).floor();
            let cen = |len: usize, d: usize| -> Vec<usize> {
                let b = if l + d == 1 {
                    0.0
                } else {
                    (len as f64 - wl) / (l + d - 1) as f64
                };
                (0..l + d)
                    .map(|i| ((wl2 + i as f64 * b).floor() - wl2) as usize)
                    .collect()
            };
            for &i in &cen(h, hd) {
                for &j in &cen(w, wd) {
                    if wl == 0.0 {
                        continue;
                    }
                    let vt = region(i, j, wl as usize, wl as usize);
                    v.iter_mut().zip(vt).for_each(|(a, b)| *a += b);
                }
            }
        }
        unit(v)
    }

    #[test]
    fn rmac_matches_naive_port_on_non_square_maps() {
        for (i, (h, w)) in [(3, 5), (7, 4), (1, 1), (4, 4), (30, 40), (2, 9)]
            .into_iter()
            .enumerate()
        {
            let map = random_map(6, h, w, 100 + i as u64);
            for l2 in MODES {
                assert_close(&rmac(&map, l2), &naive_rmac(&map, l2), 1e-5);
            }
        }
    }

    #[test]
    fn rmac_hand_computed_2x2() {
        // Locals (0,0)=(1,0), (0,1)=(0,0), (1,0)=(0,0), (1,1)=(0,1). Regions of a 2×2 map:
        // whole map (twice: v and l=1), 4 single cells (l=2), and rows {0,0,1} × cols
        // {0,0,1} (l=3), which counts cell (0,0) 4 times and (1,1) once. Zero cells add 0.
        // v = 2·(1,1)/√2 + (1,1) + (4,1) = (5+√2, 2+√2).
        let map = FeatureMap::new(2, 2, 2, vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap();
        let s = std::f64::consts::SQRT_2;
        assert_close(
            &rmac(&map, L2Mode::None),
            &unit(vec![5.0 + s, 2.0 + s]),
            1e-5,
        );
    }
}
