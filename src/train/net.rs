//! What training describes a unit with: an image (one map) or a sequence (F maps, frame
//! order) through an optional backbone tail, the head and, for sequences, the sequence
//! aggregator and its trained layer. The engine builds its graph from a [`Net`]; the plain
//! forward here is the service's own code (crate::aggregate, crate::sequence), used
//! whenever no gradient is needed and no tail runs.

use anyhow::{ensure, Result};

use crate::aggregate::Aggregator;
use crate::model::FeatureMap;
use crate::sequence::descriptors::{combine_descriptors, seqvlad_map};
use crate::sequence::layers::SeqLayer;
use crate::sequence::SeqAggregator;
use crate::train::backbone_cut::Tail;
use crate::trainable::{Layer, Layout};

/// The sequence part of a [`Net`].
#[derive(Clone, Copy)]
pub struct SeqNet<'a> {
    /// How the frames become one descriptor.
    pub kind: SeqAggregator,
    /// Frames per unit F.
    pub frames: usize,
    /// The trained layer of `fc` and `transformer`, or `seqvlad`'s non-local blocks.
    pub layer: Option<&'a SeqLayer>,
}

/// A head, after a backbone tail at some values when the backbone is fine-tuned (then the
/// cached maps are the tail's input), and over F frames when training on sequences.
#[derive(Clone, Copy)]
pub struct Net<'a> {
    /// The head.
    pub head: &'a Aggregator,
    /// The tail and its values.
    pub tail: Option<(&'a Tail, &'a [f32])>,
    /// The sequence aggregator, when units are sequences.
    pub seq: Option<SeqNet<'a>>,
}

impl<'a> Net<'a> {
    /// The head alone, over single images.
    pub fn head(head: &'a Aggregator) -> Self {
        Net {
            head,
            tail: None,
            seq: None,
        }
    }

    /// Where each trained parameter sits in the one vector the optimiser, the resume file
    /// and the engine's gradient share: the head's (`head.*`), the sequence layer's
    /// (`seq.*`), then the tail's (`tail.*`, by ONNX initializer name).
    pub fn layout(&self) -> Layout {
        let mut out = Layout::default();
        out.append("head", &self.head.layout());
        if let Some(layer) = self.seq.and_then(|s| s.layer) {
            out.append("seq", &layer.layout());
        }
        if let Some((tail, _)) = self.tail {
            out.append("tail", &tail.layout());
        }
        out
    }

    /// The current values of every trained parameter, in [`layout`](Self::layout)'s order.
    pub fn values(&self) -> Vec<f32> {
        let mut out = self.head.flat_params();
        if let Some(layer) = self.seq.and_then(|s| s.layer) {
            out.extend(layer.flat_params());
        }
        if let Some((_, values)) = self.tail {
            out.extend_from_slice(values);
        }
        out
    }

    /// Maps per unit: F for sequences, else 1.
    pub fn frames(&self) -> usize {
        self.seq.map_or(1, |s| s.frames)
    }

    /// The unit descriptor of `maps` (one unit's, frame order) with the service's forward
    /// code; the tail must be absent (its forward is the engine's).
    pub fn describe_plain(&self, maps: &[&FeatureMap]) -> Result<Vec<f32>> {
        ensure!(
            self.tail.is_none(),
            "a fine-tuned tail is described by the engine"
        );
        ensure!(
            maps.len() == self.frames(),
            "a unit of {} maps for F = {}",
            maps.len(),
            self.frames()
        );
        match self.seq {
            None => self.head.aggregate(maps[0]),
            Some(s) if s.kind == SeqAggregator::Seqvlad => {
                self.head.aggregate(&seqvlad_map(s.layer, maps)?)
            }
            Some(s) => {
                let descs = maps
                    .iter()
                    .map(|m| self.head.aggregate(m))
                    .collect::<Result<Vec<_>>>()?;
                let refs: Vec<&[f32]> = descs.iter().map(Vec::as_slice).collect();
                combine_descriptors(s.kind, s.layer, &refs)
            }
        }
    }
}

/// The trained parts of a net, to write a step's values back into.
pub struct NetMut<'a> {
    /// The head.
    pub head: &'a mut Aggregator,
    /// The sequence layer, when it has one.
    pub layer: Option<&'a mut SeqLayer>,
    /// The tail's values, when fine-tuning.
    pub tail: Option<&'a mut Vec<f32>>,
}

impl NetMut<'_> {
    /// Writes `values` (laid out as `layout`, a [`Net::layout`]) back, each group into its
    /// part; a vector or layout that does not fit is an error naming the part.
    pub fn set(self, layout: &Layout, values: &[f32]) -> Result<()> {
        layout.check_len(values, "the parameter vector")?;
        self.head.set_flat_params(&values[layout.group("head")])?;
        if let Some(layer) = self.layer {
            layer.set_flat_params(&values[layout.group("seq")])?;
        }
        if let Some(tail) = self.tail {
            let now = &values[layout.group("tail")];
            ensure!(
                now.len() == tail.len(),
                "{} values for a tail of {}",
                now.len(),
                tail.len()
            );
            tail.copy_from_slice(now);
        }
        Ok(())
    }
}
