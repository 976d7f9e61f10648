//! The trainable sequence-level layers of thesis §5.3 over the frames' single-image
//! descriptors, as the service runs them (plain Rust; `vgloc train --seq-len F` trains the
//! same layers as candle graphs in `train::engine::seq`):
//!
//! - [`SeqLayer::Fc`]: the frames' descriptors concatenated in frame order (CAT), then one
//!   fully connected layer to a fixed dimension, then L2 (Descriptor Fusion, Table 6.1);
//! - [`SeqLayer::Transformer`]: a Transformer encoder over the frame descriptors as tokens,
//!   with a learned CLS token and learned positional encodings; the CLS output, L2-normalised,
//!   is the descriptor (Table 6.2);
//! - [`SeqLayer::NonLocal`]: non-local blocks on the frames' feature maps before SeqVLAD
//!   (Table 6.5).
//!
//! `fc` and `transformer` take exactly the F frames they were trained for: their weights
//! are laid out per frame position. Non-local blocks take any F.

pub mod nonlocal;
pub mod transformer;

use anyhow::{bail, ensure, Result};
use serde::{Deserialize, Serialize};

use super::SeqAggregator;
use crate::aggregate::{l2_normalize, Linear};
use crate::trainable::{Array, Layer, Param};
pub use nonlocal::{NonLocal, NonLocalMode};
pub use transformer::{Encoder, EncoderBlock, EncoderShape};

/// How a trainable sequence layer starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum SeqInit {
    /// As the `mean` aggregator: FC averages the frames' descriptors, the encoder's CLS starts
    /// as (nearly) the mean of the normalised tokens. On a frozen backbone a random layer
    /// throws away what the single-image descriptors already rank well.
    #[default]
    Mean,
    /// PyTorch's default initialisations (`nn.Linear`, `nn.MultiheadAttention`'s Xavier).
    Random,
}

/// A trained (or initialised) sequence layer with its weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "layer")]
pub enum SeqLayer {
    /// CAT → FC → L2 over `frames` descriptors of `linear.in_dim / frames` dimensions.
    Fc {
        /// Frames per sequence.
        frames: usize,
        /// `F·D → out` weights.
        linear: Linear,
    },
    /// Transformer encoder, CLS output.
    Transformer(Encoder),
    /// Non-local blocks on the maps, then SeqVLAD.
    NonLocal(NonLocal),
}

impl SeqLayer {
    /// A CAT → FC layer for `frames` descriptors of `dim` values, to `out` dimensions.
    pub fn fc(frames: usize, dim: usize, out: usize, init: SeqInit, seed: u64) -> Result<Self> {
        ensure!(frames >= 1 && dim >= 1, "fc needs frames and a descriptor");
        let mut linear = Linear::init(frames * dim, out, seed)?;
        if init == SeqInit::Mean {
            linear.weight.iter_mut().for_each(|w| *w = 0.0);
            linear.bias.iter_mut().for_each(|b| *b = 0.0);
            for f in 0..frames {
                for i in 0..dim.min(out) {
                    linear.weight[i * frames * dim + f * dim + i] = 1.0 / frames as f32;
                }
            }
        }
        Ok(SeqLayer::Fc { frames, linear })
    }

    /// The sequence aggregator the layer belongs to.
    pub fn aggregator(&self) -> SeqAggregator {
        match self {
            SeqLayer::Fc { .. } => SeqAggregator::Fc,
            SeqLayer::Transformer(_) => SeqAggregator::Transformer,
            SeqLayer::NonLocal(_) => SeqAggregator::Seqvlad,
        }
    }

    /// Frames per sequence the layer takes, when it is laid out per frame (none: any).
    pub fn frames(&self) -> Option<usize> {
        match self {
            SeqLayer::Fc { frames, .. } => Some(*frames),
            SeqLayer::Transformer(e) => Some(e.shape.frames),
            SeqLayer::NonLocal(_) => None,
        }
    }

    /// Checks the weights and that the layer serves `kind` sequences of `frames` frames
    /// (`what` names the sequences in the error).
    pub fn fits(&self, kind: SeqAggregator, frames: usize, what: &str) -> Result<()> {
        self.check()?;
        ensure!(
            self.aggregator() == kind,
            "the trained {} layer belongs to --seq-aggregator {}, not {kind}",
            self.label(),
            self.aggregator()
        );
        if let Some(f) = self.frames() {
            ensure!(
                f == frames,
                "the {kind} layer was trained on {f}-frame sequences, but {what} have {frames}"
            );
        }
        Ok(())
    }

    /// Dimensions of each frame descriptor the layer takes (channels of each frame's map
    /// for non-local blocks).
    pub fn frame_dim(&self) -> usize {
        match self {
            SeqLayer::Fc { frames, linear } => linear.in_dim / frames.max(&1),
            SeqLayer::Transformer(e) => e.shape.dim,
            SeqLayer::NonLocal(nl) => nl.channels(),
        }
    }

    /// Checks the weights' shapes.
    pub fn check(&self) -> Result<()> {
        match self {
            SeqLayer::Fc { frames, linear } => {
                ensure!(
                    *frames >= 1 && linear.in_dim.is_multiple_of(*frames),
                    "fc layer of {} inputs for {frames} frames",
                    linear.in_dim
                );
                linear.check(linear.in_dim)
            }
            SeqLayer::Transformer(e) => e.check(),
            SeqLayer::NonLocal(nl) => nl.check(),
        }
    }

    /// The unit descriptor of one sequence from its frames' descriptors, in frame order.
    pub fn forward(&self, frames: &[&[f32]]) -> Result<Vec<f32>> {
        self.check_input(frames.len(), frames.first().map_or(0, |f| f.len()))?;
        ensure!(
            frames.iter().all(|f| f.len() == self.frame_dim()),
            "frames disagree on descriptor size"
        );
        let mut out = match self {
            SeqLayer::Fc { linear, .. } => linear.apply(&frames.concat()),
            SeqLayer::Transformer(e) => e.forward(frames),
            SeqLayer::NonLocal(_) => bail!("non-local blocks run on the frames' maps"),
        };
        l2_normalize(&mut out);
        Ok(out)
    }

    /// Refuses `count` frames of `dim` values that the layer was not trained for.
    pub fn check_input(&self, count: usize, dim: usize) -> Result<()> {
        if let Some(f) = self.frames() {
            ensure!(
                count == f,
                "this {} layer takes sequences of exactly {f} frames, got {count}",
                self.label()
            );
        }
        ensure!(
            dim == self.frame_dim(),
            "this {} layer takes frame descriptors of {} dimensions, got {dim}",
            self.label(),
            self.frame_dim()
        );
        Ok(())
    }
}

impl Layer for SeqLayer {
    /// The name in reports and `/v1/info` (`fc 336→112`, `transformer 6 blocks × 16
    /// heads…`).
    fn label(&self) -> String {
        match self {
            SeqLayer::Fc { linear, .. } => format!("fc {}→{}", linear.in_dim, linear.out_dim),
            SeqLayer::Transformer(e) => e.label(),
            SeqLayer::NonLocal(nl) => nl.label(),
        }
    }

    fn params(&self) -> Vec<Param<'_>> {
        match self {
            SeqLayer::Fc { linear: l, .. } => vec![
                Param::new("fc.weight", &[l.out_dim, l.in_dim], &l.weight),
                Param::new("fc.bias", &[l.out_dim], &l.bias),
            ],
            SeqLayer::Transformer(e) => e.params(),
            SeqLayer::NonLocal(nl) => nl.params(),
        }
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        match self {
            SeqLayer::Fc { linear, .. } => vec![&mut linear.weight, &mut linear.bias],
            SeqLayer::Transformer(e) => e.params_mut(),
            SeqLayer::NonLocal(nl) => nl.params_mut(),
        }
    }

    /// `fc` and `transformer`: B×F×D frame descriptors → B×out unit descriptors
    /// (L2-normalised); non-local blocks: B×F×C×H×W maps → the same.
    fn forward_batch(&self, x: &Array) -> Result<Array> {
        if let SeqLayer::NonLocal(nl) = self {
            return nl.forward_batch(x);
        }
        let [b, f, d] = x.shape[..] else {
            bail!(
                "{} takes B×F×D frame descriptors, got {:?}",
                self.label(),
                x.shape
            )
        };
        let mut rows = Vec::with_capacity(b);
        for unit in x.data.chunks_exact(f * d) {
            let frames: Vec<&[f32]> = unit.chunks_exact(d).collect();
            rows.push(self.forward(&frames)?);
        }
        let out = rows.first().map_or(0, Vec::len);
        Array::new(&[b, out], rows.concat())
    }

    #[cfg(feature = "train")]
    fn graph(
        &self,
        vars: &crate::trainable::graph::Vars,
        x: &candle_core::Tensor,
    ) -> Result<candle_core::Tensor> {
        use crate::trainable::graph::ops::{l2_normalize, linear};
        self.check()?;
        let out = match self {
            SeqLayer::NonLocal(nl) => return nl.graph(vars, x),
            SeqLayer::Fc { .. } => {
                let (b, f, d) = x.dims3()?;
                let (w, bias) = (vars.get("fc.weight")?, vars.get("fc.bias")?);
                linear(&x.reshape((b, f * d))?, w, Some(bias))?
            }
            SeqLayer::Transformer(e) => e.graph(vars, x)?,
        };
        Ok(l2_normalize(&out, 1)?)
    }
}

#[cfg(test)]
pub(crate) mod tests;
