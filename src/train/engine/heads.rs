//! The trainable heads as candle graphs over a batch of feature maps (B×C×H×W → B×D), with
//! their parameters as variables in [`crate::train::params`]'s layout.

use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor, Var};

use super::ops::{constant, l2_normalize, layer_norm, linear, pow, softmax};
use crate::aggregate::crn::{pool_matrix, upsample_matrix};
use crate::aggregate::pooling::GEM_EPS;
use crate::aggregate::rrm::LAYER_NORM_EPS;
use crate::aggregate::{Aggregator, L2Mode};
use crate::train::params::{check_trainable, parts};

/// A head's graph and its variables.
pub struct HeadNet {
    kind: Kind,
    vars: Vec<Var>,
}

enum Kind {
    Netvlad,
    Gem {
        l2: L2Mode,
        fc: bool,
    },
    Crn {
        fusion: Tensor,
        fusion_bias: f64,
        paddings: Vec<usize>,
    },
    Rrm,
}

impl HeadNet {
    /// The graph of `head`, its variables holding the head's current values.
    pub fn new(head: &Aggregator) -> Result<HeadNet> {
        check_trainable(head)?;
        let vars = parts(head)
            .into_iter()
            .map(|p| {
                Var::from_slice(p.values, p.shape.as_slice(), &Device::Cpu)
                    .with_context(|| format!("the engine's copy of {}", p.name))
            })
            .collect::<Result<Vec<_>>>()?;
        let kind = match head {
            Aggregator::Netvlad(_) => Kind::Netvlad,
            Aggregator::Gem { l2, fc, .. } => Kind::Gem {
                l2: *l2,
                fc: fc.is_some(),
            },
            Aggregator::Crn(crn) => {
                crn.check()?;
                let f = &crn.fusion;
                Kind::Crn {
                    fusion: constant(&f.weight, &[1, f.in_channels, 1, 1])?,
                    fusion_bias: f64::from(f.bias[0]),
                    paddings: crn.filters.iter().map(|f| f.kernel / 2).collect(),
                }
            }
            Aggregator::Rrm(_) => Kind::Rrm,
            other => bail!("{} cannot be trained", other.name()),
        };
        Ok(HeadNet { kind, vars })
    }

    /// The variables, in layout order.
    pub fn vars(&self) -> &[Var] {
        &self.vars
    }

    /// SeqVLAD (thesis §5.3.7): NetVLAD over every location of each unit's F frames, for
    /// `x` holding B units of F frames ((B·F)×C×H×W, unit-major); B×(K·C).
    pub fn forward_seqvlad(&self, x: &Tensor, frames: usize) -> Result<Tensor> {
        ensure!(
            matches!(self.kind, Kind::Netvlad),
            "seqvlad trains a NetVLAD head (--aggregator netvlad)"
        );
        let (bf, c, h, w) = x.dims4()?;
        ensure!(
            frames >= 1 && bf.is_multiple_of(frames),
            "{bf} maps are not units of {frames} frames"
        );
        // (B, F, C, HW) → (B, C, F·HW): a unit's locations frame after frame, as the
        // service's concatenated map lays them out.
        let locals = x
            .reshape((bf / frames, frames, c, h * w))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((bf / frames, c, frames * h * w))?;
        vlad(&locals, self.vars[0].as_tensor(), self.vars[1].as_tensor(), None)
    }

    /// Unit descriptors (B×D) of the maps `x` (B×C×H×W).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, c, h, w) = x.dims4()?;
        let locals = x.reshape((b, c, h * w))?;
        let v = |i: usize| self.vars[i].as_tensor();
        Ok(match self.kind {
            Kind::Netvlad => vlad(&locals, v(0), v(1), None)?,
            Kind::Gem { l2, fc } => {
                let pooled = gem(&locals, v(0), l2)?;
                let pre = match fc {
                    true => {
                        let input = match l2 {
                            L2Mode::AfterPool => l2_normalize(&pooled, 1)?,
                            _ => pooled,
                        };
                        linear(&input, v(1), Some(v(2)))?
                    }
                    false => pooled,
                };
                l2_normalize(&pre, 1)?
            }
            Kind::Crn {
                ref fusion,
                fusion_bias,
                ref paddings,
            } => {
                let mask = crn_mask(x, &self.vars[2..], (fusion, fusion_bias), paddings)?;
                vlad(&locals, v(0), v(1), Some(&mask.reshape((b, h * w))?))?
            }
            Kind::Rrm => {
                let pooled = locals.mean(2)?;
                let x = layer_norm(&pooled, v(0), v(1), f64::from(LAYER_NORM_EPS))?;
                let hidden = linear(&x, v(2), Some(v(3)))?.relu()?;
                let out = (linear(&hidden, v(4), Some(v(5)))? + x)?;
                let out = layer_norm(&out, v(6), v(7), f64::from(LAYER_NORM_EPS))?;
                l2_normalize(&out, 1)?
            }
        })
    }
}

/// CRN's mask (B×1×H×W) of the maps `x` (B×C×H×W): pool, context filters (`filters`:
/// weight, bias per filter), ReLU, the fixed fusion (weights, bias), ReLU, bilinear
/// upsampling.
fn crn_mask(
    x: &Tensor,
    filters: &[Var],
    fusion: (&Tensor, f64),
    paddings: &[usize],
) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let xn = l2_normalize(x, 1)?;
    let (ph, py) = pool_matrix(h);
    let (pw, px) = pool_matrix(w);
    let py = constant(&py, &[ph, h])?;
    let pxt = constant(&px, &[pw, w])?.t()?;
    let pooled = py.broadcast_matmul(&xn)?.broadcast_matmul(&pxt)?;
    let context = filters
        .chunks_exact(2)
        .zip(paddings)
        .map(|(wb, &pad)| {
            let bias = wb[1].as_tensor().reshape((1, (), 1, 1))?;
            pooled
                .conv2d(wb[0].as_tensor(), pad, 1, 1, 1)?
                .broadcast_add(&bias)
        })
        .collect::<candle_core::Result<Vec<_>>>()?;
    let g = Tensor::cat(&context, 1)?.relu()?;
    let small = g
        .conv2d(fusion.0, 0, 1, 1, 1)?
        .affine(1.0, fusion.1)?
        .relu()?;
    let uy = constant(&upsample_matrix(h, ph), &[h, ph])?;
    let uxt = constant(&upsample_matrix(w, pw), &[w, pw])?.t()?;
    Ok(uy.broadcast_matmul(&small)?.broadcast_matmul(&uxt)?)
}

/// GeM over the locals (B×C×L) with the one-element exponent `p`: B×C.
pub fn gem(locals: &Tensor, p: &Tensor, l2: L2Mode) -> Result<Tensor> {
    let x = match l2 {
        L2Mode::BeforePool => l2_normalize(locals, 1)?,
        _ => locals.clone(),
    };
    let x = x.clamp(GEM_EPS, f32::INFINITY)?;
    let mean = pow(&x, p)?.mean_keepdim(2)?.squeeze(2)?;
    Ok(mean.log()?.broadcast_div(p)?.exp()?)
}

/// NetVLAD over the locals (B×C×L): assignment logits `x̂·w_k`, softmax over clusters (each
/// location's weights times `mask` when given, B×L), residual sums to the centroids,
/// intra- and final L2 normalisation; B×(K·C), k-major.
pub fn vlad(
    locals: &Tensor,
    assignment: &Tensor,
    centroids: &Tensor,
    mask: Option<&Tensor>,
) -> Result<Tensor> {
    let (b, c, _) = locals.dims3()?;
    let (k, kc) = assignment.dims2()?;
    ensure!(
        kc == c,
        "feature maps have {c} channels but NetVLAD was fitted on {kc}"
    );
    let x = l2_normalize(locals, 1)?;
    let logits = assignment.broadcast_matmul(&x)?; // B×K×L
    let mut a = softmax(&logits, 1)?;
    if let Some(m) = mask {
        a = a.broadcast_mul(&m.unsqueeze(1)?)?;
    }
    let sums = a.matmul(&x.transpose(1, 2)?)?; // B×K×C
    let mass = a.sum_keepdim(2)?; // B×K×1
    let v = sums.sub(&mass.broadcast_mul(&centroids.unsqueeze(0)?)?)?;
    let v = l2_normalize(&v, 2)?.reshape((b, k * c))?;
    Ok(l2_normalize(&v, 1)?)
}
