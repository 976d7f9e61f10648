//! BoQ, Bag-of-Queries (Ali-bey et al., CVPR 2024; `amaralibey/Bag-of-Queries`,
//! `src/boq.py`): a 3×3 convolution projects the C×H×W map to `proj` channels, its H·W
//! tokens are LayerNorm'd, then `layers` [`block`]s each encode the tokens and let their
//! learned queries attend to them; the blocks' outputs (layers·Q rows of `proj`) are
//! concatenated, a Linear maps the layers·Q rows to `rows` for each channel, and the
//! `proj·rows` result is L2-normalised. Attention takes any number of tokens, so one head
//! serves maps of any size. Attention heads are `proj / 64`, as the original fixes them.

pub mod block;

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::cost::HeadCost;
use super::head::{self, Head};
use super::rrm::LayerNorm;
use super::{l2_normalize, matmul_abt, AggregatorKind, Linear};
use crate::model::FeatureMap;
use crate::trainable::{Array, Layer, Param};
pub use block::BoqBlock;

/// The sizes of a new BoQ head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct BoqShape {
    /// The projection's channels (`proj_channels`): the tokens' width.
    pub proj_channels: usize,
    /// Learned queries per block (`num_queries`).
    pub queries: usize,
    /// Blocks (`num_layers`).
    pub layers: usize,
    /// Rows per channel of the output (`row_dim`).
    pub rows: usize,
}

impl Default for BoqShape {
    /// The paper's ResNet-50 model: 512 channels, 64 queries, 2 layers, 32 rows (16384-d).
    fn default() -> Self {
        BoqShape {
            proj_channels: 512,
            queries: 64,
            layers: 2,
            rows: 32,
        }
    }
}

/// A BoQ head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Boq {
    /// `proj_c`: the 3×3 convolution (padding 1) as a Linear over C·9 taps, weights laid out
    /// as PyTorch's `P×C×3×3`.
    pub proj_c: Linear,
    /// `norm_input`.
    pub norm_input: LayerNorm,
    /// `boqs`.
    pub boqs: Vec<BoqBlock>,
    /// `fc`: layers·Q → rows.
    pub fc: Linear,
}

/// The 3×3 neighbourhoods (zero-padded) of each location of a C×H×W map, one row of C·9
/// values per location in the kernel's `c, ky, kx` order: the convolution is then one
/// matrix product with its weights.
fn im2col_3x3(map: &FeatureMap) -> Vec<f32> {
    let (c, h, w) = (map.channels, map.height, map.width);
    let mut cols = vec![0.0f32; h * w * c * 9];
    for y in 0..h {
        for x in 0..w {
            let row = &mut cols[(y * w + x) * c * 9..][..c * 9];
            for ch in 0..c {
                let plane = &map.data[ch * h * w..][..h * w];
                for ky in 0..3 {
                    let Some(sy) = (y + ky).checked_sub(1).filter(|&v| v < h) else {
                        continue;
                    };
                    for kx in 0..3 {
                        if let Some(sx) = (x + kx).checked_sub(1).filter(|&v| v < w) {
                            row[ch * 9 + ky * 3 + kx] = plane[sy * w + sx];
                        }
                    }
                }
            }
        }
    }
    cols
}

impl Boq {
    /// PyTorch's initialisation for `channels`-channel maps, `proj_channels / 64` attention
    /// heads as the original.
    pub fn new(channels: usize, shape: BoqShape, seed: u64) -> Result<Boq> {
        let p = shape.proj_channels;
        ensure!(
            p >= 64,
            "BoQ's attention has proj_channels / 64 heads as the original: {p} projection channels give none (use 64 or more)"
        );
        Boq::with_heads(channels, shape, p / 64, seed)
    }

    /// The same with `heads` attention heads (dividing `proj_channels`).
    pub fn with_heads(channels: usize, shape: BoqShape, heads: usize, seed: u64) -> Result<Boq> {
        let BoqShape {
            proj_channels: p,
            queries,
            layers,
            rows,
        } = shape;
        ensure!(
            queries >= 1 && layers >= 1 && rows >= 1,
            "BoQ needs queries, layers and rows ≥ 1"
        );
        let boqs = (0..layers as u64)
            .map(|i| BoqBlock::new(p, queries, heads, seed.wrapping_add(100 * (i + 1))))
            .collect::<Result<_>>()?;
        Ok(Boq {
            proj_c: Linear::init(channels * 9, p, seed)?,
            norm_input: LayerNorm::identity(p),
            boqs,
            fc: Linear::init(layers * queries, rows, seed.wrapping_add(1))?,
        })
    }

    fn proj(&self) -> usize {
        self.proj_c.out_dim
    }

    fn in_channels(&self) -> usize {
        self.proj_c.in_dim / 9
    }

    /// Checks that the blocks, queries and the final Linear agree with each other.
    fn check(&self) -> Result<()> {
        let p = self.proj();
        let rows: usize = self.boqs.iter().map(BoqBlock::query_count).sum();
        ensure!(
            !self.boqs.is_empty() && self.fc.in_dim == rows,
            "BoQ's fc takes {} rows, its {} blocks give {rows}",
            self.fc.in_dim,
            self.boqs.len()
        );
        for b in &self.boqs {
            ensure!(
                b.dim() == p,
                "a BoQ block is {} wide, the tokens {p}",
                b.dim()
            );
            for a in [&b.encoder.self_attn, &b.self_attn, &b.cross_attn] {
                a.check()?;
            }
        }
        Ok(())
    }
}

impl Layer for Boq {
    fn label(&self) -> String {
        let q = self.boqs.first().map_or(0, BoqBlock::query_count);
        format!(
            "boq(proj={},q={q},layers={},rows={})",
            self.proj(),
            self.boqs.len(),
            self.fc.out_dim
        )
    }

    fn params(&self) -> Vec<Param<'_>> {
        let (c, p) = (self.in_channels(), self.proj());
        let mut out = vec![
            Param::new("proj_c.weight", &[p, c, 3, 3], &self.proj_c.weight),
            Param::new("proj_c.bias", &[p], &self.proj_c.bias),
            Param::new("norm_input.weight", &[p], &self.norm_input.weight),
            Param::new("norm_input.bias", &[p], &self.norm_input.bias),
        ];
        for (i, b) in self.boqs.iter().enumerate() {
            out.extend(b.params(&format!("boqs.{i}")));
        }
        let fc = &self.fc;
        out.push(Param::new(
            "fc.weight",
            &[fc.out_dim, fc.in_dim],
            &fc.weight,
        ));
        out.push(Param::new("fc.bias", &[fc.out_dim], &fc.bias));
        out
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out: Vec<&mut [f32]> = vec![
            &mut self.proj_c.weight,
            &mut self.proj_c.bias,
            &mut self.norm_input.weight,
            &mut self.norm_input.bias,
        ];
        for b in &mut self.boqs {
            out.extend(b.params_mut());
        }
        out.extend([&mut self.fc.weight[..], &mut self.fc.bias]);
        out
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
        use crate::trainable::graph::ops::l2_normalize;
        self.check()?;
        let (b, c, h, w) = x.dims4()?;
        let p = self.proj();
        ensure!(
            c == self.in_channels(),
            "BoQ takes {}-channel maps, got {c}",
            self.in_channels()
        );
        let bias = vars.get("proj_c.bias")?.reshape((1, p, 1, 1))?;
        let y = x.conv2d(vars.get("proj_c.weight")?, 1, 1, 1, 1)?;
        let y = y.broadcast_add(&bias)?.reshape((b, p, h * w))?;
        let mut t = vars.layer_norm(&y.transpose(1, 2)?.contiguous()?, "norm_input")?;
        let mut outs = Vec::with_capacity(self.boqs.len());
        for (i, blk) in self.boqs.iter().enumerate() {
            let (next, out) = blk.graph(vars, &format!("boqs.{i}"), &t)?;
            t = next;
            outs.push(out);
        }
        let cat = candle_core::Tensor::cat(&outs, 1)?; // B × L·Q × P
        let z = vars.linear(&cat.transpose(1, 2)?.contiguous()?, "fc")?; // B × P × rows
        Ok(l2_normalize(&z.reshape((b, p * self.fc.out_dim))?, 1)?)
    }
}

impl Head for Boq {
    fn kind(&self) -> AggregatorKind {
        AggregatorKind::Boq
    }

    fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        self.check()?;
        let (c, n, p) = (map.channels, map.locations(), self.proj());
        ensure!(
            c == self.in_channels(),
            "BoQ takes {}-channel maps, got {c}",
            self.in_channels()
        );
        // The projection gives N rows of P (token-major) straight away: cols (N×C·9) · Wᵀ.
        let mut tokens = matmul_abt(&im2col_3x3(map), n, c * 9, &self.proj_c.weight, p);
        for row in tokens.chunks_exact_mut(p) {
            row.iter_mut()
                .zip(&self.proj_c.bias)
                .for_each(|(v, b)| *v += b);
            self.norm_input.apply(row);
        }
        let mut cat = Vec::with_capacity(self.fc.in_dim * p);
        for blk in &self.boqs {
            let (next, out) = blk.forward(&tokens, n);
            tokens = next;
            cat.extend(out);
        }
        // cat is L·Q × P; the fc maps each channel's L·Q values: (Pᵀ rows) → P × rows.
        let lq = self.fc.in_dim;
        let per_channel: Vec<f32> = (0..p)
            .flat_map(|ch| (0..lq).map(move |r| (ch, r)))
            .map(|(ch, r)| cat[r * p + ch])
            .collect();
        let mut out = self.fc.apply_rows(&per_channel, p);
        l2_normalize(&mut out);
        Ok(out)
    }

    fn channels(&self) -> Option<usize> {
        Some(self.in_channels())
    }

    fn output_dim(&self, _channels: usize) -> usize {
        self.proj() * self.fc.out_dim
    }

    fn cost(&self, channels: usize, height: usize, width: usize) -> HeadCost {
        let params: usize = self.params().iter().map(|p| p.values.len()).sum();
        let (n, p) = ((height * width) as u64, self.proj() as u64);
        let mut flops = 2 * n * p * channels as u64 * 9;
        for b in &self.boqs {
            let q = b.query_count() as u64;
            // Encoder: attention projections, scores and values, feed-forward.
            flops += 2 * n * 4 * p * p + 4 * n * n * p + 2 * n * 8 * p * p;
            // The queries' self-attention and the cross-attention.
            flops += 2 * q * 4 * p * p + 4 * q * q * p;
            flops += 2 * (2 * q + 2 * n) * p * p + 4 * q * n * p;
        }
        flops += 2 * p * self.fc.weight.len() as u64;
        HeadCost::new(params, flops)
    }
}

#[cfg(test)]
impl Boq {
    /// A small BoQ for the tests' maps: 4 channels of 2 heads, 2 blocks of 2 queries, 2 rows;
    /// every parameter drawn away from PyTorch's start (LayerNorms not the identity, biases
    /// not zero) and the feed-forward's first biases keeping the ReLUs' inputs positive.
    pub(crate) fn example(channels: usize) -> Boq {
        let p = 4;
        let mut b = Boq {
            proj_c: Linear::init(channels * 9, p, 7).expect("a linear"),
            norm_input: LayerNorm::identity(p),
            boqs: (0..2)
                .map(|i| BoqBlock::new(p, 2, 2, 40 + i).expect("a block"))
                .collect(),
            fc: Linear::init(4, 2, 8).expect("a linear"),
        };
        let mut r = crate::rng::Rng::new(9);
        for v in b.params_mut() {
            v.iter_mut().for_each(|x| *x += 0.2 * r.normal());
        }
        for blk in &mut b.boqs {
            blk.encoder.linear1.bias.iter_mut().for_each(|x| *x += 4.0);
        }
        b
    }
}
