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
