//! The head file `vgloc train` writes and `vgloc index --head` reads: the trained
//! aggregator (the same JSON the database's pipeline config stores) and the model it was
//! trained on.

use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::aggregate::Aggregator;
use crate::sequence::layers::SeqLayer;
use crate::sequence::SeqAggregator;

/// The value of [`HeadFile::format`].
pub const HEAD_FORMAT: &str = "vgloc-head-1";

/// A trained (or imported) aggregation head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadFile {
    /// Always [`HEAD_FORMAT`].
    pub format: String,
    /// The head.
    pub aggregator: Aggregator,
    /// Local feature channels the head takes.
    pub channels: usize,
    /// SHA-256 of the ONNX backbone it was trained on (`None` for an imported head).
    pub model_sha256: Option<String>,
    /// Where it came from (`vgloc train ...`, a checkpoint path).
    pub source: String,
    /// The fine-tuned backbone written beside it (a file name in the head's folder), when
    /// training fine-tuned one: `index --model` takes that file with this head.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backbone: Option<String>,
    /// When trained on sequences (`--seq-len F`): how the frames become one descriptor.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sequence: Option<SeqHeadPart>,
}

/// The sequence part of a head trained with `vgloc train --seq-len F`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeqHeadPart {
    /// The sequence aggregator it was trained with.
    pub aggregator: SeqAggregator,
    /// Frames per training sequence F.
    pub frames: usize,
    /// Its trained layer (`fc`, `transformer`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layer: Option<SeqLayer>,
}

impl HeadFile {
    /// Writes the file (atomically: a temporary file renamed into place).
    pub fn save(&self, path: &Path) -> Result<()> {
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec_pretty(self)?)
            .with_context(|| format!("writing {}", tmp.display()))?;
        std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))
    }

    /// Reads and checks a head file.
    pub fn load(path: &Path) -> Result<HeadFile> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading the head file {}", path.display()))?;
        let head: HeadFile = serde_json::from_str(&text).with_context(|| {
            format!(
                "{} is not a vgloc head file (written by `vgloc train` or `vgloc models build --weights`)",
                path.display()
            )
        })?;
        ensure!(
            head.format == HEAD_FORMAT,
            "{} has format '{}', expected '{HEAD_FORMAT}'",
            path.display(),
            head.format
        );
        Ok(head)
    }

    /// Refuses a head trained on another backbone file, or one whose channels differ from
    /// what the model gives (when the model card states it).
    pub fn check_model(&self, sha256: &str, channels: Option<usize>) -> Result<()> {
        if let Some(want) = &self.model_sha256 {
            if want != sha256 {
                bail!(
                    "the head was trained on the features of a model with sha256 {want}, not this one ({sha256}): \
                     its descriptors would be meaningless"
                );
            }
        }
        if let Some(c) = channels {
            ensure!(
                c == self.channels,
                "the head takes {}-channel feature maps but the model gives {c} channels",
                self.channels
            );
        }
        Ok(())
    }
}
