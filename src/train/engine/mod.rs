//! The training engine: every trained layer is a candle graph (each layer's own, beside its
//! service forward: [`crate::trainable::Layer::graph`]), and candle's reverse-mode autodiff
//! gives the gradient (no hand-written backward pass).
//!
//! [`Trainee`] puts a [`Net`]'s layers together (tail, head, sequence aggregator) over
//! variables looked up by name, [`loss`] holds the triplet loss, [`multi_similarity`] the
//! multi-similarity loss, and [`objective_and_grad`] is one optimiser step's work, its
//! gradient in the net's [`Layout`].

pub mod loss;
pub mod multi_similarity;

use anyhow::{bail, ensure, Result};
use candle_core::{Device, Tensor, Var};

use crate::aggregate::Aggregator;
use crate::model::FeatureMap;
use crate::sequence::SeqAggregator;
use crate::train::backbone_cut::{self, Tail};
use crate::train::net::Net;
pub use crate::train::objective::{Objective, StepLoss, TripletSlots};
use crate::trainable::graph::ops::l2_normalize;
use crate::trainable::graph::Vars;
use crate::trainable::{Layer, Layout};

/// Maps described per engine batch outside training steps (mining, validation).
const DESCRIBE_BATCH: usize = 32;

/// What a step trains, as variables: the head's, the sequence layer's when units are
/// sequences with one, and a fine-tuned backbone tail's.
pub struct Trainee<'a> {
    net: Net<'a>,
    head: Vars,
    seq: Option<Vars>,
    tail: Option<Vars>,
}

impl<'a> Trainee<'a> {
    /// Variables for what `net` describes with, at its current values.
    pub fn new(net: Net<'a>) -> Result<Trainee<'a>> {
        net.head.check_trainable()?;
        let seq = match net.seq {
            Some(s) if s.kind == SeqAggregator::Clip => {
                bail!("clip descriptors come from a clip model, not trained")
            }
            Some(s) if s.kind == SeqAggregator::Seqvlad => {
                ensure!(
                    matches!(net.head, Aggregator::Netvlad(_)),
                    "seqvlad trains a NetVLAD head (--aggregator netvlad)"
                );
                s.layer
            }
            Some(s) if matches!(s.kind, SeqAggregator::Fc | SeqAggregator::Transformer) => {
                match s.layer {
                    Some(l) => Some(l),
                    None => bail!("{} needs its layer", s.kind),
                }
            }
            _ => None,
        };
        let seq = match (net.seq, seq) {
            (Some(s), Some(layer)) => {
                layer.fits(s.kind, s.frames, "the training units")?;
                Some(Vars::new(&layer.label(), &layer.params())?)
            }
            _ => None,
        };
        let tail = match net.tail {
            Some((t, values)) => Some(Vars::from_layout("the backbone tail", &t.layout(), values)?),
            None => None,
        };
        Ok(Trainee {
            head: Vars::new(&net.head.label(), &net.head.params())?,
            seq,
            tail,
            net,
        })
    }

    /// The same in a training step: dropout layers draw their masks from `seed`.
    pub fn training(self, seed: u64) -> Trainee<'a> {
        Trainee {
            head: self.head.training(seed),
            ..self
        }
    }

    /// Maps per unit.
    pub fn frames(&self) -> usize {
        self.net.frames()
    }

    /// Unit descriptors (B×D) of the maps `x` (B units of F maps, unit-major:
    /// (B·F)×C×H×W; the cut tensor with a tail).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = match (self.net.tail, &self.tail) {
            (Some((t, _)), Some(vars)) => backbone_cut::graph::forward(t, vars, x)?,
            _ => x.clone(),
        };
        let head = self.net.head;
        let Some(s) = self.net.seq else {
            return head.graph(&self.head, &x);
        };
        let (bf, c, h, w) = x.dims4()?;
        let f = s.frames;
        ensure!(
            f >= 1 && bf.is_multiple_of(f),
            "{bf} maps are not units of {f} frames"
        );
        let b = bf / f;
        if s.kind == SeqAggregator::Seqvlad {
            let x = match (s.layer, &self.seq) {
                (Some(layer), Some(vars)) => layer.graph(vars, &x.reshape((b, f, c, h, w))?)?,
                _ => x,
            };
            // SeqVLAD (thesis §5.3.7): NetVLAD over every location of the unit's F frames,
            // frame after frame, as the service's concatenated map lays them out.
            let locals = x
                .reshape((b, f, c, h * w))?
                .transpose(1, 2)?
                .contiguous()?
                .reshape((b, c, f * h * w))?;
            return crate::aggregate::netvlad::vlad_graph(&locals, &self.head, None);
        }
        let per_frame = head.graph(&self.head, &x)?;
        let d = per_frame.dims2()?.1;
        let frames = per_frame.reshape((b, f, d))?;
        match (s.kind, s.layer, &self.seq) {
            (SeqAggregator::Cat, ..) => Ok(l2_normalize(&frames.reshape((b, f * d))?, 1)?),
            // The service sums too and normalises after: the same direction.
            (SeqAggregator::Mean, ..) => Ok(l2_normalize(&frames.sum(1)?, 1)?),
            (_, Some(layer), Some(vars)) => layer.graph(vars, &frames),
            (kind, ..) => bail!("{kind} has no trainable graph"),
        }
    }

    /// Every variable with its name in the net's layout (`head.*`, `seq.*`, `tail.*`), in
    /// that order.
    fn named_vars(&self) -> Vec<(String, &Var)> {
        let groups = [
            ("head", Some(&self.head)),
            ("seq", self.seq.as_ref()),
            ("tail", self.tail.as_ref()),
        ];
        groups
            .into_iter()
            .filter_map(|(g, v)| v.map(|v| (g, v)))
            .flat_map(|(g, vars)| {
                vars.named()
                    .iter()
                    .map(move |(n, v)| (format!("{g}.{n}"), v))
            })
            .collect()
    }
}

/// The feature maps `tail` (at `values`) makes of the cut maps `maps`.
pub fn run_tail(tail: &Tail, values: &[f32], maps: &[FeatureMap]) -> Result<Vec<FeatureMap>> {
    let vars = Vars::from_layout("the backbone tail", &tail.layout(), values)?;
    let mut out = Vec::with_capacity(maps.len());
    for m in maps {
        let y = backbone_cut::graph::forward(tail, &vars, &stack(&[m])?)?;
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
/// maps each, unit-major), summed and divided by `count`, and its gradient in
/// [`Net::layout`]'s layout.
pub fn loss_and_grad(
    net: Net,
    maps: &[FeatureMap],
    triplets: &[TripletSlots],
    margin: f32,
    count: usize,
) -> Result<(f64, Vec<f32>)> {
    let objective = Objective::Triplet {
        triplets,
        margin,
        count,
    };
    let step = objective_and_grad(net, maps, &objective, None)?;
    Ok((step.loss, step.grad))
}

/// `objective` of `net` over `maps` (units of `net.frames()` maps, unit-major) and its
/// gradient in [`Net::layout`]'s layout; `dropout_seed` makes it a training step whose
/// dropout layers (SALAD's) draw their masks from it (none: as in eval mode).
pub fn objective_and_grad(
    net: Net,
    maps: &[FeatureMap],
    objective: &Objective,
    dropout_seed: Option<u64>,
) -> Result<StepLoss> {
    let layout = net.layout();
    let net = match dropout_seed {
        Some(seed) => Trainee::new(net)?.training(seed),
        None => Trainee::new(net)?,
    };
    let desc = describe(&net, maps)?;
    let (mean, pairs) = match objective {
        Objective::Triplet {
            triplets,
            margin,
            count,
        } => {
            let total = loss::triplet(&desc, triplets, *margin)?;
            (total.affine(1.0 / (*count).max(1) as f64, 0.0)?, (0, 0))
        }
        Objective::MultiSimilarity { labels, ms } => {
            let (loss, mined) = multi_similarity::multi_similarity(&desc, labels, ms)?;
            (loss, (mined.positives.len(), mined.negatives.len()))
        }
    };
    let grads = mean.backward()?;
    let vars = net.named_vars();
    let mut engine = Layout::default();
    for (name, var) in &vars {
        engine.push(name, var.dims());
    }
    layout.expect_same(&engine, "the engine's variables")?;
    let mut flat = Vec::with_capacity(layout.len());
    for (_, var) in vars {
        match grads.get(var) {
            Some(g) => flat.extend(g.flatten_all()?.to_vec1::<f32>()?),
            None => flat.extend(std::iter::repeat_n(0.0, var.elem_count())),
        }
    }
    Ok(StepLoss {
        loss: f64::from(mean.to_scalar::<f32>()?),
        grad: flat,
        pairs,
    })
}

#[cfg(test)]
mod seq_tests;
#[cfg(test)]
mod tests;
