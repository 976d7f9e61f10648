//! The training engine: every trained layer is a candle graph, and candle's reverse-mode
//! autodiff gives the gradient (no hand-written backward pass).
//!
//! [`ops`] holds the small differentiable operations, [`heads`] the trainable heads built
//! from them, [`loss`] the triplet loss; [`loss_and_grad`] is one optimiser step's work.

pub mod heads;
pub mod loss;
pub mod ops;

use anyhow::{ensure, Result};
use candle_core::{Device, Tensor};

use crate::aggregate::Aggregator;
use crate::model::FeatureMap;
pub use heads::HeadNet;

/// The engine is built in (see `absent.rs` for a build without the `train` feature).
pub fn available() -> Result<()> {
    Ok(())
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

/// Descriptors (N×D, in `maps` order) of `net` over maps that may differ in size: each shape
/// runs as one batch.
pub fn describe(net: &HeadNet, maps: &[FeatureMap]) -> Result<Tensor> {
    let mut order: Vec<usize> = (0..maps.len()).collect();
    order.sort_by_key(|&i| (maps[i].channels, maps[i].height, maps[i].width));
    let mut outs = Vec::new();
    for group in order.chunk_by(|&a, &b| {
        let (x, y) = (&maps[a], &maps[b]);
        (x.channels, x.height, x.width) == (y.channels, y.height, y.width)
    }) {
        let group: Vec<&FeatureMap> = group.iter().map(|&i| &maps[i]).collect();
        outs.push(net.forward(&stack(&group)?)?);
    }
    let sorted = Tensor::cat(&outs, 0)?;
    if order.windows(2).all(|w| w[0] < w[1]) {
        return Ok(sorted);
    }
    // Row r of `sorted` is map order[r]: put each map's row back at its own place.
    let mut place = vec![0u32; maps.len()];
    for (r, &i) in order.iter().enumerate() {
        place[i] = r as u32;
    }
    let place = Tensor::from_vec(place, maps.len(), &Device::Cpu)?;
    Ok(sorted.index_select(&place, 0)?)
}

/// The triplet loss of `head` over `triplets` (slots into `maps`), summed and divided by
/// `count`, and its gradient in [`crate::train::params`]'s layout.
pub fn loss_and_grad(
    head: &Aggregator,
    maps: &[FeatureMap],
    triplets: &[TripletSlots],
    margin: f32,
    count: usize,
) -> Result<(f64, Vec<f32>)> {
    let net = HeadNet::new(head)?;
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
mod tests;
