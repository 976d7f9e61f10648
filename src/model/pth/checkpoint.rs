//! One entry point for the checkpoint files released models come in, told apart by their
//! first bytes, not their extension (a `.ckpt` is a torch zip, a `.pth` may be either
//! torch layout, a `model.safetensors` is neither):
//!
//! * PyTorch `.pth` (zip or legacy stream, [`super::parse_pth`]);
//! * Lightning `.ckpt` — a torch zip whose dict holds the weights under `state_dict`, beside
//!   `epoch`, `optimizer_states`, `hyper_parameters`…; training scripts' `.pth` files that
//!   wrap them under `state_dict` or `model_state_dict` are unwrapped the same way;
//! * `.safetensors` ([`super::safetensors`]).

use super::safetensors::{looks_like_safetensors, parse_safetensors};
use super::{parse_pth, StateDict};
use anyhow::{bail, Context, Result};
use std::path::Path;

/// The layout a checkpoint was read from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointFormat {
    /// PyTorch's zip archive (`torch.save` ≥ 1.6; Lightning's `.ckpt`).
    TorchZip,
    /// PyTorch's legacy pickle stream.
    TorchLegacy,
    /// A `.safetensors` file.
    Safetensors,
}

/// Keys under which training checkpoints wrap the model's weights, tried in this order.
pub const WRAPPERS: [&str; 2] = ["state_dict", "model_state_dict"];

/// Reads a checkpoint of any supported layout (see the module docs); errors name the file.
pub fn load_checkpoint(path: &Path) -> Result<StateDict> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    parse_checkpoint(&bytes)
        .map(|(sd, _)| sd)
        .with_context(|| format!("reading checkpoint {}", path.display()))
}

/// The layout of checkpoint bytes, from their magic bytes.
pub fn detect(bytes: &[u8]) -> Result<CheckpointFormat> {
    if bytes.starts_with(b"PK\x03\x04") {
        return Ok(CheckpointFormat::TorchZip);
    }
    // Before the pickle test: a header length's first byte may be 0x80 too.
    if looks_like_safetensors(bytes) {
        return Ok(CheckpointFormat::Safetensors);
    }
    if bytes.first() == Some(&0x80) {
        return Ok(CheckpointFormat::TorchLegacy);
    }
    if bytes.is_empty() {
        bail!("empty file: not a checkpoint");
    }
    let head: Vec<String> = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
    bail!(
        "not a checkpoint: it starts with bytes [{}], which are neither a PyTorch zip or pickle \
         nor a safetensors header",
        head.join(" ")
    )
}

/// Parses checkpoint bytes: the state dict (unwrapped from `state_dict` /
/// `model_state_dict` when the file wraps it) and the layout it came in.
pub fn parse_checkpoint(bytes: &[u8]) -> Result<(StateDict, CheckpointFormat)> {
    let format = detect(bytes)?;
    let sd = match format {
        CheckpointFormat::Safetensors => parse_safetensors(bytes)?,
        _ => unwrap_state_dict(parse_pth(bytes)?),
    };
    Ok((sd, format))
}

/// The entries under the first of [`WRAPPERS`] that holds tensors, without that prefix;
/// `sd` itself when none does (a bare state dict).
pub fn unwrap_state_dict(sd: StateDict) -> StateDict {
    for w in WRAPPERS {
        let prefix = format!("{w}.");
        if sd.keys().any(|k| k.starts_with(&prefix)) {
            return sd
                .into_iter()
                .filter_map(|(k, v)| Some((k.strip_prefix(&prefix)?.to_string(), v)))
                .collect();
        }
    }
    sd
}
