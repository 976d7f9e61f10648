//! Conv-AP (Ali-bey et al., GSV-Cities 2022; `amaralibey/MixVPR`,
//! `models/aggregators/convap.py`): a 1×1 convolution to `out` channels, adaptive average
//! pooling to `s1`×`s2` cells, flattened channel-major, L2. Any backbone's map; the
//! descriptor is `out·s1·s2` long.

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::cost::HeadCost;
use super::head::{self, Head};
use super::{l2_normalize, AggregatorKind, Linear};
use crate::model::FeatureMap;
use crate::trainable::{Array, Layer, Param};

/// GSV-Cities' defaults: 512 channels pooled to 2×2 (2048 dimensions).
pub const DEFAULT_OUT: usize = 512;
/// The pooled grid's side.
pub const DEFAULT_CELLS: usize = 2;

/// A Conv-AP head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConvAp {
    /// The 1×1 convolution `channel_pool` (C → out), as a Linear over each location.
    pub channel_pool: Linear,
    /// Pooled rows.
    pub s1: usize,
    /// Pooled columns.
    pub s2: usize,
}

/// PyTorch's `AdaptiveAvgPool` bins along a side of `n` cut into `s`: bin `i` covers
/// `floor(i·n/s) .. ceil((i+1)·n/s)`; as an `s`×`n` averaging matrix.
pub fn adaptive_pool_matrix(n: usize, s: usize) -> Vec<f32> {
    let mut m = vec![0.0f32; s * n];
    for i in 0..s {
        let (lo, hi) = (i * n / s, ((i + 1) * n).div_ceil(s));
        for j in lo..hi {
            m[i * n + j] = 1.0 / (hi - lo) as f32;
        }
    }
    m
}

impl ConvAp {
    /// PyTorch's default initialisation for `channels` in, `out` out, pooled to `s1`×`s2`.
    pub fn new(channels: usize, out: usize, s1: usize, s2: usize, seed: u64) -> Result<ConvAp> {
        ensure!(
            s1 >= 1 && s2 >= 1,
            "Conv-AP pools to at least 1×1, got {s1}×{s2}"
        );
        Ok(ConvAp {
            channel_pool: Linear::init(channels, out, seed)?,
            s1,
            s2,
        })
    }

    fn check(&self, map: &FeatureMap) -> Result<()> {
        self.channel_pool.check(map.channels)?;
        ensure!(
            map.height >= self.s1 && map.width >= self.s2,
            "Conv-AP pools to {}×{} cells, more than the {}×{} map has",
            self.s1,
            self.s2,
            map.height,
            map.width
        );
        Ok(())
    }
}

impl Layer for ConvAp {
    fn label(&self) -> String {
        let out = self.channel_pool.out_dim;
        format!("convap(out={out},{}x{})", self.s1, self.s2)
    }

    fn params(&self) -> Vec<Param<'_>> {
        let c = &self.channel_pool;
        vec![
            Param::new(
                "channel_pool.weight",
                &[c.out_dim, c.in_dim, 1, 1],
                &c.weight,
            ),
            Param::new("channel_pool.bias", &[c.out_dim], &c.bias),
        ]
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let c = &mut self.channel_pool;
        vec![&mut c.weight, &mut c.bias]
    }

    fn forward_batch(&self, x: &Array) -> Result<Array> {
        head::forward_batch(self, x)
    }

    #[cfg(feature = "train")]
    fn graph(
        &self,
        vars: &crate::trainable::graph::Vars,
        x: &candle_core::Tensor,
    ) -> Result<candle_core::Tensor> {
        use crate::trainable::graph::ops::{constant, l2_normalize};
        let (b, c, h, w) = x.dims4()?;
        let out = self.channel_pool.out_dim;
        let y = vars
            .conv1x1(&x.reshape((b, c, h * w))?, "channel_pool")?
            .reshape((b, out, h, w))?;
        let ph = constant(&adaptive_pool_matrix(h, self.s1), &[self.s1, h])?;
        let pwt = constant(&adaptive_pool_matrix(w, self.s2), &[self.s2, w])?.t()?;
        let pooled = ph.broadcast_matmul(&y)?.broadcast_matmul(&pwt)?;
        Ok(l2_normalize(
            &pooled.reshape((b, out * self.s1 * self.s2))?,
            1,
        )?)
    }
}

impl Head for ConvAp {
    fn kind(&self) -> AggregatorKind {
        AggregatorKind::Convap
    }

    fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        self.check(map)?;
        let (h, w) = (map.height, map.width);
        let cp = &self.channel_pool;
        let y = cp.apply_columns(&map.data, h * w);
        let (ph, pw) = (
            adaptive_pool_matrix(h, self.s1),
            adaptive_pool_matrix(w, self.s2),
        );
        let mut out = Vec::with_capacity(cp.out_dim * self.s1 * self.s2);
        for plane in y.chunks_exact(h * w) {
            for i in 0..self.s1 {
                for j in 0..self.s2 {
                    let mut sum = 0.0f32;
                    for (r, &a) in ph[i * h..(i + 1) * h].iter().enumerate() {
                        if a == 0.0 {
                            continue;
                        }
                        let row = &plane[r * w..(r + 1) * w];
                        let dot: f32 = (row.iter().zip(&pw[j * w..(j + 1) * w]))
                            .map(|(v, b)| v * b)
                            .sum();
                        sum += a * dot;
                    }
                    out.push(sum);
                }
            }
        }
        l2_normalize(&mut out);
        Ok(out)
    }

    fn channels(&self) -> Option<usize> {
        Some(self.channel_pool.in_dim)
    }

    fn output_dim(&self, _channels: usize) -> usize {
        self.channel_pool.out_dim * self.s1 * self.s2
    }

    fn cost(&self, channels: usize, height: usize, width: usize) -> HeadCost {
        let cp = &self.channel_pool;
        let macs = (cp.out_dim * channels * height * width) as u64;
        HeadCost::new(cp.weight.len() + cp.bias.len(), macs)
    }
}

#[cfg(test)]
impl ConvAp {
    /// A Conv-AP of 3 channels pooled to 2×2 (the maps of the tests are 3×4 and 5×6).
    pub(crate) fn example(channels: usize) -> ConvAp {
        ConvAp::new(channels, 3, 2, 2, 5).expect("a valid head")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adaptive_bins_follow_pytorch() {
        // 5 into 2: [0, 3) and [2, 5), overlapping at 2, as torch's adaptive pools do.
        let m = adaptive_pool_matrix(5, 2);
        let third = 1.0 / 3.0;
        assert_eq!(
            m,
            [third, third, third, 0.0, 0.0, 0.0, 0.0, third, third, third]
        );
        // Even splits are plain means.
        assert_eq!(
            adaptive_pool_matrix(4, 2),
            [0.5, 0.5, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5]
        );
    }

    #[test]
    fn too_small_a_map_is_refused() {
        let head = ConvAp::new(2, 3, 2, 2, 0).unwrap();
        let map = FeatureMap::new(2, 1, 3, vec![0.5; 6]).unwrap();
        let e = head.aggregate(&map).unwrap_err().to_string();
        assert!(e.contains("2×2 cells, more than the 1×3 map"), "{e}");
    }
}
