//! A Transformer encoder over a sequence's frame descriptors (thesis §5.3.2, Table 6.2): the
//! F descriptors are the tokens, a learned CLS token is prepended, learned positional
//! encodings are added, then `blocks` pre-norm encoder blocks (multi-head self-attention and
//! a ReLU MLP, each with a residual connection); the CLS output is the descriptor.
//!
//! Pre-norm (`norm_first`) rather than the 2017 post-norm: the residual stream then carries
//! the tokens unchanged through a block whose branches give nothing, which is what lets the
//! `mean` start rank as the frames' mean from the first step. No dropout (the service's
//! forward pass and training's are the same function).

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::SeqInit;
use crate::aggregate::attention::scaled_dot_product;
use crate::aggregate::rrm::LayerNorm;
use crate::aggregate::Linear;
use crate::rng::Rng;
use crate::trainable::{Array, Layer, Param};

/// The sizes of an encoder.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EncoderShape {
    /// Frames per sequence (tokens besides CLS).
    pub frames: usize,
    /// Token dimension (the frame descriptor's).
    pub dim: usize,
    /// Attention heads (dividing `dim`).
    pub heads: usize,
    /// Encoder blocks.
    pub blocks: usize,
    /// Hidden units of each block's MLP.
    pub ff: usize,
}

/// One pre-norm encoder block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderBlock {
    /// Before attention.
    pub ln1: LayerNorm,
    /// `D → 3D`: queries, keys, values (nn.MultiheadAttention's `in_proj`).
    pub qkv: Linear,
    /// `D → D` after the heads are concatenated.
    pub out: Linear,
    /// Before the MLP.
    pub ln2: LayerNorm,
    /// `D → ff`, ReLU.
    pub ff1: Linear,
    /// `ff → D`.
    pub ff2: Linear,
}

/// The encoder and its learned tokens.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Encoder {
    /// Sizes.
    pub shape: EncoderShape,
    /// The CLS token (D).
    pub cls: Vec<f32>,
    /// Positional encodings, CLS first ((F+1)×D).
    pub pos: Vec<f32>,
    /// The blocks.
    pub blocks: Vec<EncoderBlock>,
}

/// Standard deviation of the small random draws (CLS, positions, the `mean` start's
/// queries and keys), as timm's ViT draws its tokens.
const SMALL_STD: f32 = 0.02;

impl Encoder {
    /// A new encoder of `shape`, started as `init` says, random parts drawn from `seed`.
    pub fn new(shape: EncoderShape, init: SeqInit, seed: u64) -> Result<Encoder> {
        let EncoderShape {
            frames,
            dim,
            heads,
            blocks,
            ff,
        } = shape;
        ensure!(
            frames >= 1 && blocks >= 1 && ff >= 1 && dim >= 1,
            "the transformer needs frames, blocks, a token dimension and MLP units ≥ 1"
        );
        ensure!(
            heads >= 1 && dim.is_multiple_of(heads),
            "{heads} attention heads do not divide the {dim}-dimensional frame descriptors (--seq-heads)"
        );
        let mut rng = Rng::new(seed);
        let mut small =
            |n: usize| -> Vec<f32> { (0..n).map(|_| SMALL_STD * rng.normal()).collect() };
        let (cls, pos) = match init {
            SeqInit::Mean => (vec![0.0; dim], vec![0.0; (frames + 1) * dim]),
            SeqInit::Random => (small(dim), small((frames + 1) * dim)),
        };
        let mut out = Vec::with_capacity(blocks);
        for b in 0..blocks as u64 {
            let s = seed.wrapping_add(1000 * (b + 1));
            let mut qkv = Linear::init(dim, 3 * dim, s)?;
            let mut attn_out = Linear::init(dim, dim, s + 1)?;
            let ff1 = Linear::init(dim, ff, s + 2)?;
            let mut ff2 = Linear::init(ff, dim, s + 3)?;
            qkv.bias.iter_mut().for_each(|v| *v = 0.0);
            attn_out.bias.iter_mut().for_each(|v| *v = 0.0);
            match init {
                SeqInit::Random => {
                    // nn.MultiheadAttention: Xavier-uniform in_proj over its 3D×D matrix.
                    let bound = (6.0 / (4 * dim) as f32).sqrt();
                    let mut r = Rng::new(s + 4);
                    qkv.weight
                        .iter_mut()
                        .for_each(|w| *w = r.range_f32(-bound, bound));
                }
                SeqInit::Mean => {
                    // Small queries and keys: near-uniform attention that still has a
                    // gradient (both at zero would be a saddle neither leaves). Values and
                    // the output projection are the identity; the MLP adds nothing yet.
                    let mut r = Rng::new(s + 4);
                    for w in &mut qkv.weight[..2 * dim * dim] {
                        *w = SMALL_STD * r.normal();
                    }
                    let v = &mut qkv.weight[2 * dim * dim..];
                    v.iter_mut().for_each(|w| *w = 0.0);
                    for i in 0..dim {
                        v[i * dim + i] = 1.0;
                    }
                    attn_out = Linear::identity(dim, dim)?;
                    ff2.weight.iter_mut().for_each(|w| *w = 0.0);
                    ff2.bias.iter_mut().for_each(|w| *w = 0.0);
                }
            }
            out.push(EncoderBlock {
                ln1: LayerNorm::identity(dim),
                qkv,
                out: attn_out,
                ln2: LayerNorm::identity(dim),
                ff1,
                ff2,
            });
        }
        Ok(Encoder {
            shape,
            cls,
            pos,
            blocks: out,
        })
    }

    /// Checks every weight's shape against [`shape`](Self::shape).
    pub fn check(&self) -> Result<()> {
        let EncoderShape {
            frames,
            dim,
            heads,
            blocks,
            ff,
        } = self.shape;
        ensure!(
            heads >= 1 && dim.is_multiple_of(heads),
            "{heads} heads do not divide {dim}"
        );
        ensure!(
            self.cls.len() == dim && self.pos.len() == (frames + 1) * dim,
            "transformer tokens do not match its shape"
        );
        ensure!(
            self.blocks.len() == blocks,
            "{} blocks, the shape says {blocks}",
            self.blocks.len()
        );
        for b in &self.blocks {
            for ln in [&b.ln1, &b.ln2] {
                ensure!(
                    ln.weight.len() == dim && ln.bias.len() == dim,
                    "layer norm size"
                );
            }
            for (l, i, o) in [
                (&b.qkv, dim, 3 * dim),
                (&b.out, dim, dim),
                (&b.ff1, dim, ff),
                (&b.ff2, ff, dim),
            ] {
                ensure!(
                    l.in_dim == i && l.out_dim == o,
                    "a transformer linear layer is {}→{}, expected {i}→{o}",
                    l.in_dim,
                    l.out_dim
                );
                l.check(i)?;
            }
        }
        Ok(())
    }

    /// The CLS output (not normalised) for the frames' descriptors, in frame order.
    pub fn forward(&self, frames: &[&[f32]]) -> Vec<f32> {
        let d = self.shape.dim;
        let mut x: Vec<Vec<f32>> = std::iter::once(self.cls.as_slice())
            .chain(frames.iter().copied())
            .zip(self.pos.chunks_exact(d))
            .map(|(t, p)| t.iter().zip(p).map(|(a, b)| a + b).collect())
            .collect();
        let t = x.len();
        // Each Linear runs once over all T tokens (one matrix product).
        let add_rows = |x: &mut [Vec<f32>], y: &[f32]| {
            x.iter_mut()
                .zip(y.chunks_exact(d))
                .for_each(|(r, y)| add(r, y));
        };
        for b in &self.blocks {
            let h: Vec<f32> = x.iter().flat_map(|r| normed(&b.ln1, r)).collect();
            let ctx = attention(&h, t, &b.qkv, self.shape.heads);
            add_rows(&mut x, &b.out.apply_rows(&ctx, t));
            let h: Vec<f32> = x.iter().flat_map(|r| normed(&b.ln2, r)).collect();
            let mut hidden = b.ff1.apply_rows(&h, t);
            hidden.iter_mut().for_each(|v| *v = v.max(0.0));
            add_rows(&mut x, &b.ff2.apply_rows(&hidden, t));
        }
        x.swap_remove(0)
    }
}

impl Layer for Encoder {
    fn label(&self) -> String {
        let s = self.shape;
        format!(
            "transformer {} blocks × {} heads, d {}, ff {}",
            s.blocks, s.heads, s.dim, s.ff
        )
    }

    /// CLS, positions, then per block ln1, ln2, qkv, out, ff1, ff2 (each weight then bias).
    fn params(&self) -> Vec<Param<'_>> {
        let d = self.shape.dim;
        let mut out = vec![
            Param::new("cls", &[d], &self.cls),
            Param::new("pos", &[self.shape.frames + 1, d], &self.pos),
        ];
        for (i, b) in self.blocks.iter().enumerate() {
            for (name, ln) in [("ln1", &b.ln1), ("ln2", &b.ln2)] {
                out.push(Param::new(format!("{i}.{name}.weight"), &[d], &ln.weight));
                out.push(Param::new(format!("{i}.{name}.bias"), &[d], &ln.bias));
            }
            for (name, l) in [
                ("qkv", &b.qkv),
                ("out", &b.out),
                ("ff1", &b.ff1),
                ("ff2", &b.ff2),
            ] {
                let shape = [l.out_dim, l.in_dim];
                out.push(Param::new(format!("{i}.{name}.weight"), &shape, &l.weight));
                out.push(Param::new(
                    format!("{i}.{name}.bias"),
                    &[l.out_dim],
                    &l.bias,
                ));
            }
        }
        out
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out: Vec<&mut [f32]> = vec![&mut self.cls, &mut self.pos];
        for b in &mut self.blocks {
            out.extend([
                &mut b.ln1.weight[..],
                &mut b.ln1.bias,
                &mut b.ln2.weight,
                &mut b.ln2.bias,
            ]);
            for l in [&mut b.qkv, &mut b.out, &mut b.ff1, &mut b.ff2] {
                out.push(&mut l.weight);
                out.push(&mut l.bias);
            }
        }
        out
    }

    /// B×F×D frame descriptors → B×D CLS outputs (not normalised).
    fn forward_batch(&self, x: &Array) -> Result<Array> {
        let [b, f, d] = x.shape[..] else {
            anyhow::bail!(
                "an encoder takes B×F×D frame descriptors, got {:?}",
                x.shape
            )
        };
        self.check()?;
        ensure!(
            (f, d) == (self.shape.frames, self.shape.dim),
            "this encoder takes {}×{} frames, got {f}×{d}",
            self.shape.frames,
            self.shape.dim
        );
        let mut out = Vec::with_capacity(b * d);
        for unit in x.data.chunks_exact(f * d) {
            let frames: Vec<&[f32]> = unit.chunks_exact(d).collect();
            out.extend(self.forward(&frames));
        }
        Array::new(&[b, d], out)
    }

    #[cfg(feature = "train")]
    fn graph(
        &self,
        vars: &crate::trainable::graph::Vars,
        x: &candle_core::Tensor,
    ) -> Result<candle_core::Tensor> {
        use crate::trainable::graph::ops::attention;
        let linear = |x: &candle_core::Tensor, name: &str| vars.linear(x, name);
        let norm = |x: &candle_core::Tensor, name: &str| vars.layer_norm(x, name);
        let (b, f, d) = x.dims3()?;
        let t = f + 1;
        let cls = vars
            .get("cls")?
            .reshape((1, 1, d))?
            .broadcast_as((b, 1, d))?;
        let pos = vars.get("pos")?.reshape((1, t, d))?;
        let mut h = candle_core::Tensor::cat(&[&cls.contiguous()?, x], 1)?.broadcast_add(&pos)?;
        for blk in 0..self.shape.blocks {
            let qkv = linear(&norm(&h, &format!("{blk}.ln1"))?, &format!("{blk}.qkv"))?;
            let part = |i: usize| qkv.narrow(2, i * d, d);
            let ctx = attention(&part(0)?, &part(1)?, &part(2)?, self.shape.heads)?;
            h = (h + linear(&ctx, &format!("{blk}.out"))?)?;
            let hidden =
                linear(&norm(&h, &format!("{blk}.ln2"))?, &format!("{blk}.ff1"))?.relu()?;
            h = (h + linear(&hidden, &format!("{blk}.ff2"))?)?;
        }
        Ok(h.narrow(1, 0, 1)?.squeeze(1)?.contiguous()?)
    }
}

fn normed(ln: &LayerNorm, x: &[f32]) -> Vec<f32> {
    let mut v = x.to_vec();
    ln.apply(&mut v);
    v
}

fn add(x: &mut [f32], y: &[f32]) {
    x.iter_mut().zip(y).for_each(|(a, b)| *a += b);
}

/// Multi-head scaled dot-product self-attention of the `t` rows of `h` (T×D, row-major),
/// the heads concatenated (before the output projection), row-major T×D.
fn attention(h: &[f32], t: usize, qkv: &Linear, heads: usize) -> Vec<f32> {
    let d = qkv.in_dim;
    let proj = qkv.apply_rows(h, t);
    let part = |i: usize| -> Vec<f32> {
        (proj.chunks_exact(3 * d))
            .flat_map(|row| row[i * d..(i + 1) * d].iter().copied())
            .collect()
    };
    scaled_dot_product(&part(0), &part(1), &part(2), (t, t, d), heads)
}
