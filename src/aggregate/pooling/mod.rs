//! Pooling aggregators (GeM, MAC, SPoC, R-MAC) over a channel-major feature map.
//!
//! Each function expects a non-empty, consistent map ([`super::Aggregator::aggregate`]
//! checks that) and returns an L2-normalised C-dim descriptor. GeM, the trainable one, is
//! its own unit ([`gem`]); MAC, SPoC and R-MAC have no parameters.

mod gem;

use std::borrow::Cow;

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::cost::HeadCost;
use super::head::{self, Head};
use super::{l2_normalize, AggregatorKind, L2Mode, NORM_EPS};
use crate::model::FeatureMap;
use crate::trainable::{Array, Layer};
#[cfg(feature = "train")]
pub use gem::gem_graph;
pub use gem::{gem, Gem, GEM_EPS};
/// Added to region norms in R-MAC (cirtorch's `eps`).
const RMAC_EPS: f32 = 1e-6;
/// R-MAC scales L.
const RMAC_LEVELS: usize = 3;
/// Desired overlap of neighbouring R-MAC regions.
const RMAC_OVERLAP: f32 = 0.4;

/// The values to pool, channel-major: the map's own, or, for `before_pool`, a copy with
/// each location's C-dim feature L2-normalised.
pub(crate) fn pool_input(map: &FeatureMap, l2: L2Mode) -> Cow<'_, [f32]> {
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

/// A pooling head without parameters: its name, kind and function.
macro_rules! parameterless_pooling {
    ($(#[$doc:meta])* $name:ident, $label:literal, $kind:ident, $pool:ident) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
        pub struct $name {
            /// Normalisation around the pooling.
            pub l2: L2Mode,
        }

        impl Layer for $name {
            fn label(&self) -> String {
                format!(concat!($label, "(l2={})"), self.l2)
            }

            fn forward_batch(&self, x: &Array) -> Result<Array> {
                head::forward_batch(self, x)
            }
        }

        impl Head for $name {
            fn kind(&self) -> AggregatorKind {
                AggregatorKind::$kind
            }

            fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
                Ok($pool(map, self.l2))
            }

            fn cost(&self, _channels: usize, _height: usize, _width: usize) -> HeadCost {
                HeadCost::new(0, 0)
            }
        }
    };
}

parameterless_pooling!(
    /// Max pooling.
    Mac, "mac", Mac, mac
);
parameterless_pooling!(
    /// Average (sum) pooling.
    Spoc, "spoc", Spoc, spoc
);
parameterless_pooling!(
    /// Regional max pooling over 3 scales.
    Rmac, "rmac", Rmac, rmac
);

#[cfg(test)]
pub(crate) mod tests;
