//! `--train-backbone` / `--train-from`: where a backbone is cut for fine-tuning, the frozen
//! prefix written for the runtime to cache, and the fine-tuned model written beside the head.
//!
//! "Last stage" follows the deep visual geo-localization benchmark per architecture:
//! ResNet trains from conv4_x (`layer3`) on (conv4 cut: conv4_x; conv5 cut: conv4_x and
//! conv5_x); VGG-16 trains its last five layers (conv5_1 … conv5_3, `features.24` on);
//! EfficientNet-Lite trains the last stage the model keeps (its trailing blocks of one width).

use anyhow::{bail, Context, Result};
use prost::Message;
use std::path::{Path, PathBuf};
use tract_onnx::pb::ModelProto;

use super::backbone_cut::{split, Tail};
use crate::model::onnx_build::save_model;
use crate::model::ModelCard;

/// Which part of the backbone trains with the head.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum TrainBackbone {
    /// None: the head trains on the frozen backbone's cached maps.
    #[default]
    None,
    /// The last stage, as the benchmark fine-tunes it (see the module docs).
    LastStage,
}

/// A backbone split for fine-tuning.
pub struct Split {
    /// The whole model as read.
    pub model: ModelProto,
    /// Its trainable tail.
    pub tail: Tail,
    /// The frozen prefix (its output is the tail's input).
    pub prefix: ModelProto,
}

/// Reads an ONNX file.
pub fn read_model(path: &Path) -> Result<ModelProto> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    ModelProto::decode(bytes.as_slice())
        .with_context(|| format!("{} is not an ONNX model", path.display()))
}

/// The node the tail starts at, for `choice` on `model` (`from`: the user's node name).
pub fn cut_node(
    model: &ModelProto,
    choice: TrainBackbone,
    from: Option<&str>,
) -> Result<Option<String>> {
    if let Some(node) = from {
        return Ok(Some(node.to_string()));
    }
    if choice == TrainBackbone::None {
        return Ok(None);
    }
    let graph = model
        .graph
        .as_ref()
        .context("the ONNX model has no graph")?;
    let names: Vec<&str> = graph.node.iter().map(|n| n.name.as_str()).collect();
    let first = |prefix: &str| {
        names
            .iter()
            .find(|n| n.starts_with(prefix))
            .map(|n| n.to_string())
    };
    // ResNet: conv4_x is layer3.
    if let Some(n) = first("layer3.") {
        return Ok(Some(n));
    }
    // VGG-16: conv5_1 is features.24.
    if let Some(n) = first("features.24_") {
        return Ok(Some(n));
    }
    // EfficientNet-Lite: the trailing blocks whose projection has the last block's width.
    let width = |block: usize| -> Option<i64> {
        let prefix = format!("_blocks.{block}._project_conv_");
        let node = graph.node.iter().find(|n| n.name.starts_with(&prefix))?;
        let w = node.input.get(1)?;
        graph
            .initializer
            .iter()
            .find(|t| &t.name == w)?
            .dims
            .first()
            .copied()
    };
    let blocks = (0..).take_while(|&b| width(b).is_some()).count();
    if blocks > 0 {
        let last = width(blocks - 1);
        let mut start = blocks - 1;
        while start > 0 && width(start - 1) == last {
            start -= 1;
        }
        return Ok(first(&format!("_blocks.{start}.")));
    }
    bail!(
        "--train-backbone last-stage knows ResNet, VGG-16 and EfficientNet-Lite as the zoo builds \
         them; for this model name the first node to train with --train-from NODE"
    )
}

/// Splits `model` at `node`.
pub fn prepare(model: ModelProto, node: &str) -> Result<Split> {
    let (prefix, tail) = split(&model, node)?;
    tracing::info!(
        "fine-tuning the backbone from node {node}: {} tail nodes, {} trainable values",
        tail.nodes.len(),
        tail.len()
    );
    Ok(Split {
        model,
        tail,
        prefix,
    })
}

/// `HEAD.backbone.onnx` for a head file `HEAD.json` (or `HEAD`): the fine-tuned model,
/// named after the head; its sidecar is `HEAD.backbone.json`.
pub fn backbone_path(out: &Path) -> PathBuf {
    let stem = match out.extension().and_then(|e| e.to_str()) {
        Some("json") => out.with_extension(""),
        _ => out.to_path_buf(),
    };
    let mut name = stem.file_name().unwrap_or_default().to_os_string();
    name.push(".backbone.onnx");
    out.with_file_name(name)
}

/// Writes the prefix for the runtime (beside `out`), returning its path.
pub fn write_prefix(split: &Split, out: &Path) -> Result<PathBuf> {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".prefix.onnx");
    let path = out.with_file_name(name);
    save_model(&split.prefix, &path)?;
    Ok(path)
}

/// Writes the fine-tuned model (`values` for the tail) and its sidecar (the original card's
/// input, mean and std; provenance saying what it is) beside `out`; returns its SHA-256.
pub fn save(split: &Split, values: &[f32], card: &ModelCard, out: &Path) -> Result<String> {
    let path = backbone_path(out);
    let model = super::backbone_cut::export(&split.model, &split.tail, values)?;
    let tmp = path.with_extension("onnx.tmp");
    save_model(&model, &tmp)?;
    std::fs::rename(&tmp, &path).with_context(|| format!("writing {}", path.display()))?;
    let mut card = card.clone();
    card.provenance = Some(format!(
        "fine-tuned by vgloc train from node {} of {}",
        split.tail.from,
        card.provenance.as_deref().unwrap_or(&card.name)
    ));
    card.weights_sha256 = None;
    card.save(&path)?;
    crate::model::zoo::sha256_file(&path)
}
