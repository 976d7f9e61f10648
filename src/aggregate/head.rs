//! What every aggregation method is to the rest of vgloc: a [`Layer`] (parameters by name,
//! the service's forward, the training graph) that turns one feature map into a descriptor,
//! with its dimensions and costs. [`super::Aggregator`] dispatches to its variants' heads.

use anyhow::Result;

use super::cost::HeadCost;
use super::AggregatorKind;
use crate::model::FeatureMap;
use crate::trainable::{Array, Layer};

/// One aggregation method.
pub trait Head: Layer {
    /// Which method it is.
    fn kind(&self) -> AggregatorKind;

    /// The L2-normalised descriptor of `map` (non-empty and consistent: checked by the
    /// caller); fails when the map does not fit the weights.
    fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>>;

    /// The channel count its weights fix, if any.
    fn channels(&self) -> Option<usize> {
        None
    }

    /// Descriptor length for maps of `channels` channels.
    fn output_dim(&self, channels: usize) -> usize {
        channels
    }

    /// Its parameters (as PyTorch's `parameters()` counts them, frozen ones included) and
    /// FLOPs on a `channels`×`height`×`width` map, counted as the backbone's are (2 per
    /// multiply-add of matrix products and convolutions; element-wise work left out).
    fn cost(&self, channels: usize, height: usize, width: usize) -> HeadCost;
}

/// [`Layer::forward_batch`] of a head: `x` is B×C×H×W maps, the result B×D descriptors.
pub fn forward_batch(head: &dyn Head, x: &Array) -> Result<Array> {
    let [b, c, h, w] = x.shape[..] else {
        anyhow::bail!("a head takes B×C×H×W maps, got {:?}", x.shape)
    };
    let mut rows = Vec::with_capacity(b);
    for m in x.data.chunks_exact(c * h * w) {
        let map = FeatureMap::new(c, h, w, m.to_vec())?;
        super::check_map(&map)?;
        rows.push(head.aggregate(&map)?);
    }
    let d = rows.first().map_or(0, Vec::len);
    Array::new(&[b, d], rows.concat())
}
