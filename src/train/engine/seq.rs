//! The sequence-level layers as candle graphs over a batch of frame descriptors (B×F×D →
//! B×out, L2-normalised): `cat`, `mean`, and the trainable `fc` and `transformer` of
//! [`crate::sequence::layers`], whose forward code they reproduce; and `seqvlad`'s
//! non-local blocks over the frames' maps ((B·F)×C×H×W → the same).

use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor, Var};

use super::ops::{l2_normalize, layer_norm, softmax};
use crate::aggregate::rrm::LAYER_NORM_EPS;
use crate::sequence::layers::nonlocal::Attend;
use crate::sequence::layers::{EncoderShape, SeqLayer};
use crate::sequence::SeqAggregator;

/// A sequence aggregator's graph and its variables (none for `cat` and `mean`).
pub struct SeqLayerNet {
    kind: SeqAggregator,
    shape: Option<EncoderShape>,
    /// The non-local blocks' kinds and residual weights.
    nonlocal: Vec<(Attend, f64)>,
    vars: Vec<Var>,
}

impl SeqLayerNet {
    /// The graph of `kind` (with its trained `layer` for `fc` and `transformer`, its
    /// non-local blocks for `seqvlad`).
    pub fn new(kind: SeqAggregator, layer: Option<&SeqLayer>) -> Result<SeqLayerNet> {
        let mut nonlocal = Vec::new();
        let (vars, shape) = match (kind, layer) {
            (SeqAggregator::Cat | SeqAggregator::Mean, _) => (Vec::new(), None),
            (SeqAggregator::Fc | SeqAggregator::Transformer | SeqAggregator::Seqvlad, Some(l)) => {
                l.check()?;
                ensure!(
                    l.aggregator() == kind,
                    "a {} layer does not serve {kind}",
                    l.describe()
                );
                let vars = l
                    .parts()
                    .into_iter()
                    .map(|(name, shape, values)| {
                        Var::from_slice(values, shape.as_slice(), &Device::Cpu)
                            .with_context(|| format!("the engine's copy of {name}"))
                    })
                    .collect::<Result<Vec<_>>>()?;
                let shape = match l {
                    SeqLayer::Transformer(e) => Some(e.shape),
                    SeqLayer::NonLocal(nl) => {
                        nonlocal = (nl.blocks.iter())
                            .map(|b| (b.attend, f64::from(b.residual)))
                            .collect();
                        None
                    }
                    SeqLayer::Fc { .. } => None,
                };
                (vars, shape)
            }
            (SeqAggregator::Fc | SeqAggregator::Transformer, None) => {
                bail!("{kind} needs its layer")
            }
            (SeqAggregator::Seqvlad, None) => bail!("plain seqvlad runs on the maps, in the head"),
            (SeqAggregator::Clip, _) => {
                bail!("clip descriptors come from a clip model, not trained")
            }
        };
        Ok(SeqLayerNet {
            kind,
            shape,
            nonlocal,
            vars,
        })
    }

    /// The maps `x` ((B·F)×C×H×W, B units of F frames, unit-major) after the non-local
    /// blocks.
    pub fn forward_maps(&self, x: &Tensor, frames: usize) -> Result<Tensor> {
        ensure!(
            !self.nonlocal.is_empty(),
            "{} has no non-local blocks",
            self.kind
        );
        let (bf, c, h, w) = x.dims4()?;
        let (b, l) = (bf / frames, h * w);
        // Tokens (B, F, L, C), frame-major like the service's.
        let mut t = x
            .reshape((b, frames, c, l))?
            .transpose(2, 3)?
            .contiguous()?;
        for (i, &(attend, residual)) in self.nonlocal.iter().enumerate() {
            let v = |j: usize| self.vars[8 * i + j].as_tensor();
            let k = v(0).dims2()?.0;
            let project = |j: usize| linear3(&t, v(j), v(j + 1));
            let (theta, phi, g) = (project(0)?, project(2)?, project(4)?);
            // Each group of positions that attend to each other becomes one batch row.
            let (groups, group, back): (usize, usize, bool) = match attend {
                Attend::Spatial => (b * frames, l, false),
                Attend::Temporal => (b * l, frames, true),
                Attend::All => (b, frames * l, false),
            };
            let arrange = |m: Tensor| -> candle_core::Result<Tensor> {
                let m = if back {
                    m.transpose(1, 2)?.contiguous()?
                } else {
                    m
                };
                m.reshape((groups, group, k))
            };
            let (theta, phi, g) = (arrange(theta)?, arrange(phi)?, arrange(g)?);
            let att = softmax(&theta.matmul(&phi.transpose(1, 2)?.contiguous()?)?, 2)?;
            let mut y = att.matmul(&g)?;
            y = match back {
                true => y
                    .reshape((b, l, frames, k))?
                    .transpose(1, 2)?
                    .contiguous()?,
                false => y.reshape((b, frames, l, k))?,
            };
            let z = linear3(&y, v(6), v(7))?;
            t = (t + z.affine(residual, 0.0)?)?;
        }
        Ok(t.transpose(2, 3)?.contiguous()?.reshape((bf, c, h, w))?)
    }

    /// The variables, in [`SeqLayer::parts`]' order.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// Unit descriptors (B×out) of the frame descriptors `x` (B×F×D).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, f, d) = x.dims3()?;
        let v = |i: usize| self.vars[i].as_tensor();
        let out = match self.kind {
            SeqAggregator::Cat => x.reshape((b, f * d))?,
            // The service sums too and normalises after: the same direction.
            SeqAggregator::Mean => x.sum(1)?,
            SeqAggregator::Fc => x
                .reshape((b, f * d))?
                .matmul(&v(0).t()?)?
                .broadcast_add(v(1))?,
            SeqAggregator::Transformer => {
                let shape = self.shape.context("transformer shape")?;
                encoder(x, &self.vars, shape)?
            }
            SeqAggregator::Seqvlad => bail!("seqvlad runs on the maps, in the head"),
            SeqAggregator::Clip => bail!("clip descriptors come from a clip model, not trained"),
        };
        Ok(l2_normalize(&out, 1)?)
    }
}

/// `x · wᵀ + b` over the last dimension of a (…)×T×in tensor.
fn linear3(x: &Tensor, w: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    x.broadcast_matmul(&w.t()?)?.broadcast_add(b)
}

/// The encoder's CLS output (B×D) for tokens `x` (B×F×D); `vars` in
/// [`crate::sequence::layers::Encoder::parts`]' order.
fn encoder(x: &Tensor, vars: &[Var], shape: EncoderShape) -> Result<Tensor> {
    let (b, f, d) = x.dims3()?;
    let (heads, dh) = (shape.heads, d / shape.heads);
    let v = |i: usize| vars[i].as_tensor();
    let cls = v(0)
        .reshape((1, 1, d))?
        .broadcast_as((b, 1, d))?
        .contiguous()?;
    let mut h = Tensor::cat(&[&cls, x], 1)?.broadcast_add(&v(1).reshape((1, f + 1, d))?)?;
    let t = f + 1;
    let eps = f64::from(LAYER_NORM_EPS);
    let scale = 1.0 / (dh as f64).sqrt();
    for blk in 0..shape.blocks {
        // Per block: ln1 (w, b), ln2 (w, b), qkv, out, ff1, ff2 (each w, b).
        let o = 2 + 12 * blk;
        let n = layer_norm(&h, v(o), v(o + 1), eps)?;
        let qkv = linear3(&n, v(o + 4), v(o + 5))?;
        let split = |i: usize| -> candle_core::Result<Tensor> {
            qkv.narrow(2, i * d, d)?
                .reshape((b, t, heads, dh))?
                .transpose(1, 2)?
                .contiguous()
        };
        let (q, k, val) = (split(0)?, split(1)?, split(2)?);
        let logits = q
            .matmul(&k.transpose(2, 3)?.contiguous()?)?
            .affine(scale, 0.0)?;
        let ctx = softmax(&logits, 3)?
            .matmul(&val)?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((b, t, d))?;
        h = (h + linear3(&ctx, v(o + 6), v(o + 7))?)?;
        let n = layer_norm(&h, v(o + 2), v(o + 3), eps)?;
        let hidden = linear3(&n, v(o + 8), v(o + 9))?.relu()?;
        h = (h + linear3(&hidden, v(o + 10), v(o + 11))?)?;
    }
    Ok(h.narrow(1, 0, 1)?.squeeze(1)?.contiguous()?)
}
