//! The training engine: every trained layer is a candle graph, and candle's reverse-mode
//! autodiff gives the gradient (no hand-written backward pass).
//!
//! [`ops`] holds the small differentiable operations, [`heads`] the trainable heads built
//! from them, [`loss`] the triplet loss; [`loss_and_grad`] is one optimiser step's work.

pub mod heads;
mod kernels;
pub mod loss;
pub mod ops;
pub mod seq;
pub mod tail;

use anyhow::{ensure, Context, Result};
use candle_core::{Device, Tensor, Var};

use crate::model::FeatureMap;
use crate::sequence::SeqAggregator;
use crate::train::backbone_cut::Tail;
use crate::train::net::{Net, SeqNet};
pub use heads::HeadNet;
use seq::SeqLayerNet;

/// Maps described per engine batch outside training steps (mining, validation).
const DESCRIBE_BATCH: usize = 32;

/// What a step trains: the head, the sequence layer when units are sequences, and a
/// backbone tail with its current values when the backbone is fine-tuned.
pub struct Trainee<'a> {
    head: HeadNet,
    seq: Option<(SeqNet<'a>, Option<SeqLayerNet>)>,
    tail: Option<(&'a Tail, Vec<Var>)>,
}

impl<'a> Trainee<'a> {
    /// Variables for what `net` describes with, at its current values.
    pub fn new(net: Net<'a>) -> Result<Trainee<'a>> {
        let tail = match net.tail {
            Some((t, values)) => {
                let vars = t
                    .split_values(values)?
                    .into_iter()
                    .map(|(p, now)| {
                        Var::from_slice(now, p.shape.as_slice(), &Device::Cpu)
                            .with_context(|| format!("the engine's copy of {}", p.name))
                    })
                    .collect::<Result<Vec<_>>>()?;
                Some((t, vars))
            }
            None => None,
        };
        let seq = match net.seq {
            Some(s) if s.kind == SeqAggregator::Seqvlad && s.layer.is_none() => Some((s, None)),
            Some(s) => Some((s, Some(SeqLayerNet::new(s.kind, s.layer)?))),
            None => None,
        };
        Ok(Trainee {
            head: HeadNet::new(net.head)?,
            seq,
            tail,
        })
    }

    /// Maps per unit.
    pub fn frames(&self) -> usize {
        self.seq.as_ref().map_or(1, |(s, _)| s.frames)
    }

    /// Unit descriptors (B×D) of the maps `x` (B units of F maps, unit-major:
    /// (B·F)×C×H×W; the cut tensor with a tail).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = match &self.tail {
            Some((t, vars)) => {
                let params: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
                tail::forward(t, &params, x)?
            }
            None => x.clone(),
        };
        match &self.seq {
            None => self.head.forward(&x),
            Some((s, None)) => self.head.forward_seqvlad(&x, s.frames),
            Some((s, Some(layer))) if s.kind == SeqAggregator::Seqvlad => self
                .head
                .forward_seqvlad(&layer.forward_maps(&x, s.frames)?, s.frames),
            Some((s, Some(layer))) => {
                let per_frame = self.head.forward(&x)?;
                let (bf, d) = per_frame.dims2()?;
                layer.forward(&per_frame.reshape((bf / s.frames, s.frames, d))?)
            }
        }
    }

    /// Every variable: the head's, the sequence layer's, then the tail's (the optimiser's
    /// layout).
    pub fn vars(&self) -> Vec<&Var> {
        let mut v: Vec<&Var> = self.head.vars().iter().collect();
        if let Some((_, Some(l))) = &self.seq {
            v.extend(l.vars());
        }
        if let Some((_, t)) = &self.tail {
            v.extend(t.iter());
        }
        v
    }
}

/// The feature maps `tail` (at `values`) makes of the cut maps `maps`.
pub fn run_tail(tail: &Tail, values: &[f32], maps: &[FeatureMap]) -> Result<Vec<FeatureMap>> {
    let params = tail
        .split_values(values)?
        .into_iter()
        .map(|(p, now)| Tensor::from_slice(now, p.shape.as_slice(), &Device::Cpu))
        .collect::<candle_core::Result<Vec<_>>>()?;
    let mut out = Vec::with_capacity(maps.len());
    for m in maps {
        let y = tail::forward(tail, &params, &stack(&[m])?)?;
        let (_, c, h, w) = y.dims4()?;
        out.push(FeatureMap::new(
            c,
            h,
            w,
            y.flatten_all()?.to_vec1::<f32>()?,
        )?);
    }
    Ok(out)
}

/// Unit descriptors, row after row, of `maps` (units of `net.frames()` maps, unit-major)
/// under `net`, through the engine (with a tail; training describes without one by the
/// service's forward code).
pub fn describe_through_tail(net: Net, maps: &[FeatureMap]) -> Result<Vec<f32>> {
    let net = Trainee::new(net)?;
    let mut out = Vec::new();
    for chunk in maps.chunks(DESCRIBE_BATCH * net.frames()) {
        out.extend(describe(&net, chunk)?.flatten_all()?.to_vec1::<f32>()?);
    }
    Ok(out)
}

/// The engine is built in (see `absent.rs` for a build without the `train` feature); the
/// process's allocator is readied for it.
pub fn available() -> Result<()> {
    keep_freed_memory();
    Ok(())
}

/// Keeps the engine's freed tensors in the process's heap. A step allocates and frees
/// tensors of tens of MB per operation; glibc's defaults give each back to the system and
/// fault it in again, which was 40 % of a fine-tuning step (Lite0's last stage, 48 maps:
/// 2.4 s → 1.5 s with this). The heap then holds the step's peak, which it needs anyway.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt is thread-safe and only sets allocator parameters; a value glibc
    // refuses leaves its default in place.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

/// A (query, positive, negative) triplet as positions in a batch of maps.
pub type TripletSlots = [usize; 3];

/// Stacks maps of one shape into a B×C×H×W tensor.
pub fn stack(maps: &[&FeatureMap]) -> Result<Tensor> {
    let first = maps.first().expect("a non-empty group");
    let (c, h, w) = (first.channels, first.height, first.width);
    let mut data = Vec::with_capacity(maps.len() * c * h * w);
    for m in maps {
        ensure!(
            (m.channels, m.height, m.width) == (c, h, w) && m.data.len() == c * h * w,
            "a batch group mixes map shapes"
        );
        data.extend_from_slice(&m.data);
    }
    Ok(Tensor::from_vec(data, (maps.len(), c, h, w), &Device::Cpu)?)
}

/// Unit descriptors (N×D, in unit order) of `net` over `maps` (units of `net.frames()`
/// maps, unit-major) whose sizes may differ between units: each shape runs as one batch.
pub fn describe(net: &Trainee, maps: &[FeatureMap]) -> Result<Tensor> {
    let f = net.frames();
    ensure!(
        !maps.is_empty() && maps.len().is_multiple_of(f),
        "{} maps are not units of {f} frames",
        maps.len()
    );
    let shape = |u: usize| {
        let m = &maps[u * f];
        (m.channels, m.height, m.width)
    };
    let mut order: Vec<usize> = (0..maps.len() / f).collect();
    order.sort_by_key(|&u| shape(u));
    let mut outs = Vec::new();
    for group in order.chunk_by(|&a, &b| shape(a) == shape(b)) {
        let group: Vec<&FeatureMap> = group
            .iter()
            .flat_map(|&u| &maps[u * f..(u + 1) * f])
            .collect();
        outs.push(net.forward(&stack(&group)?)?);
    }
    let sorted = Tensor::cat(&outs, 0)?;
    if order.windows(2).all(|w| w[0] < w[1]) {
        return Ok(sorted);
    }
    // Row r of `sorted` is unit order[r]: put each unit's row back at its own place.
    let mut place = vec![0u32; order.len()];
    for (r, &i) in order.iter().enumerate() {
        place[i] = r as u32;
    }
    let place = Tensor::from_vec(place, order.len(), &Device::Cpu)?;
    Ok(sorted.index_select(&place, 0)?)
}

/// The triplet loss of `net` over `triplets` (slots of units of `maps`: `net.frames()`
/// maps each, unit-major), summed and divided by `count`, and its gradient: the head's in
/// [`crate::train::params`]'s layout, the sequence layer's, then the tail's.
pub fn loss_and_grad(
    net: Net,
    maps: &[FeatureMap],
    triplets: &[TripletSlots],
    margin: f32,
    count: usize,
) -> Result<(f64, Vec<f32>)> {
    let net = Trainee::new(net)?;
    let desc = describe(&net, maps)?;
    let total = loss::triplet(&desc, triplets, margin)?;
    let mean = total.affine(1.0 / count.max(1) as f64, 0.0)?;
    let grads = mean.backward()?;
    let mut flat = Vec::new();
    for var in net.vars() {
        match grads.get(var) {
            Some(g) => flat.extend(g.flatten_all()?.to_vec1::<f32>()?),
            None => flat.extend(std::iter::repeat_n(0.0, var.elem_count())),
        }
    }
    Ok((f64::from(mean.to_scalar::<f32>()?), flat))
}

#[cfg(test)]
mod seq_tests;
#[cfg(test)]
mod tail_tests;
#[cfg(test)]
mod tests;
