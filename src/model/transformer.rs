//! What the sidecar says about a transformer backbone whose runs are not shaped as a CNN's
//! ([`TransformerSpec`] in [`super::ModelCard::transformer`], the sidecar's `clip` field):
//!
//! * [`TransformerOutput::FrameTokens`] (ViT, CCT: each sees one frame): the ONNX input is
//!   `N×3×H×W` (one frame per batch item) and the output `N×T×D` tokens; each frame's tokens
//!   come back as a `D×1×T` feature map, so that any aggregator (NetVLAD, GeM, …) and the
//!   sequence aggregators (`seqvlad` over the F·T tokens of a sequence, `cat`) take them as
//!   local features.
//! * [`TransformerOutput::ClipDescriptor`] (TimeSformer, a *whole-clip model*): the ONNX input
//!   is `N×F×3×H×W` (F fixed at build time) and the output one descriptor per clip, `N×D`. The
//!   backbone runs a whole number of clips: `run(input, batch)` takes `batch = clips × F`
//!   frames and returns one [`super::BackboneOutput::Descriptor`] per clip.
//!
//! In vgloc's code "clip" means only the F frames a whole-clip model sees at once (and
//! `SeqAggregator::Clip`, its descriptor); ONNX's `Clip` operator is a clamp.

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

/// What a transformer backbone returns (the sidecar's `clip.output`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum TransformerOutput {
    /// One descriptor per clip of `frames` frames (`N×F×3×H×W → N×D`): a whole-clip model.
    #[serde(rename = "descriptor")]
    ClipDescriptor,
    /// Per-frame tokens (`N×3×H×W → N×T×D`).
    #[serde(rename = "tokens")]
    FrameTokens,
}

/// The `clip` field of a sidecar.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TransformerSpec {
    /// What the model returns.
    pub output: TransformerOutput,
    /// Frames per clip: fixed for a whole-clip model; `None` for a tokens model (frames are
    /// run as a batch, any count).
    #[serde(default)]
    pub frames: Option<usize>,
    /// Tokens per frame of a tokens model, when known.
    #[serde(default)]
    pub tokens: Option<usize>,
}

impl TransformerSpec {
    /// A whole-clip model of `frames` frames.
    pub fn whole_clip(frames: usize) -> Self {
        TransformerSpec {
            output: TransformerOutput::ClipDescriptor,
            frames: Some(frames),
            tokens: None,
        }
    }

    /// A per-frame tokens model of `tokens` tokens per frame.
    pub fn frame_tokens(tokens: usize) -> Self {
        TransformerSpec {
            output: TransformerOutput::FrameTokens,
            frames: None,
            tokens: Some(tokens),
        }
    }

    /// The fixed frame count of a whole-clip model (`None` for a tokens model).
    pub fn clip_frames(&self) -> Option<usize> {
        match self.output {
            TransformerOutput::ClipDescriptor => self.frames,
            TransformerOutput::FrameTokens => None,
        }
    }

    /// Checks the spec, so that a bad sidecar fails when it is read.
    pub fn validate(&self) -> Result<()> {
        if self.output == TransformerOutput::ClipDescriptor {
            ensure!(
                matches!(self.frames, Some(f) if (1..=1024).contains(&f)),
                "a descriptor clip model needs clip.frames between 1 and 1024 (got {:?})",
                self.frames
            );
        }
        ensure!(
            self.tokens != Some(0),
            "clip.tokens must be positive when given"
        );
        Ok(())
    }
}

/// Input shape and number of outputs of a run of `batch` frames of a model with
/// `transformer`: `[batch, 3, H, W]` and `batch` outputs, or for a whole-clip model of F frames
/// `[batch / F, F, 3, H, W]` and `batch / F` outputs (an error names the frame count when
/// `batch` is no multiple of F).
pub fn run_shape(
    transformer: Option<&TransformerSpec>,
    batch: usize,
    height: usize,
    width: usize,
) -> Result<(Vec<usize>, usize)> {
    match transformer.and_then(TransformerSpec::clip_frames) {
        Some(f) => {
            ensure!(
                batch > 0 && batch.is_multiple_of(f),
                "this model takes clips of exactly {f} frames (N×{f}×3×H×W, its sidecar's clip.frames): \
                 got {batch} frame(s); use sequences of {f} frames (--seq-len {f} / {f} frames per request)"
            );
            Ok((vec![batch / f, f, 3, height, width], batch / f))
        }
        None => Ok((vec![batch, 3, height, width], batch)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clip_runs_take_whole_clips_and_say_why_not() {
        let d = TransformerSpec::whole_clip(3);
        assert_eq!(
            run_shape(Some(&d), 6, 32, 48).unwrap(),
            (vec![2, 3, 3, 32, 48], 2)
        );
        let e = run_shape(Some(&d), 1, 32, 48).unwrap_err().to_string();
        assert!(e.contains("exactly 3 frames") && e.contains("got 1"), "{e}");
        let t = TransformerSpec::frame_tokens(4);
        assert_eq!(run_shape(Some(&t), 5, 8, 8).unwrap(), (vec![5, 3, 8, 8], 5));
        assert!(TransformerSpec { frames: None, ..d }.validate().is_err());
        let json = serde_json::to_string(&d).unwrap();
        assert_eq!(serde_json::from_str::<TransformerSpec>(&json).unwrap(), d);
    }
}
