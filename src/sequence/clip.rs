//! Sequences with a whole-clip model, a backbone that describes a clip of F frames itself (a
//! sidecar with `clip.output = descriptor`, e.g. `vgloc models build timesformer-b16`): the sequence
//! aggregator `clip` runs the model once per window of exactly its F frames and keeps its
//! descriptor (L2-normalised, as any model descriptor). Per-frame tokens models (ViT, CCT)
//! need nothing here: their tokens are local features, and `seqvlad` / `cat` / `mean` take
//! them as they take a CNN's feature maps.

use super::windows::Sequences;
use super::{SeqAggregator, SeqDatabase, SeqMeta, WindowOptions};
use crate::dataset::check_same_zone;
use crate::model::ModelCard;
use crate::query::build::{assemble, fitted_pipeline, BuildOptions};
use crate::query::extract::{for_each_output, ExtractOptions};
use crate::query::Pipeline;
use anyhow::{bail, ensure, Result};
use image::RgbImage;
use std::path::{Path, PathBuf};

/// The fixed frame count of a whole-clip model (`None` for any other model).
pub fn clip_frames(card: &ModelCard) -> Option<usize> {
    card.transformer.and_then(|t| t.clip_frames())
}

/// The sequence aggregator a model implies when none is asked for: `clip` for a whole-clip
/// model, else `seqvlad`.
pub fn default_aggregator(card: &ModelCard) -> SeqAggregator {
    match clip_frames(card) {
        Some(_) => SeqAggregator::Clip,
        None => SeqAggregator::Seqvlad,
    }
}

/// Checks that `kind` and the model fit: `clip` needs a whole-clip model, and a whole-clip
/// model only makes `clip` descriptors.
pub fn check_aggregator(card: &ModelCard, kind: SeqAggregator) -> Result<()> {
    match (kind, clip_frames(card)) {
        (SeqAggregator::Clip, None) => bail!(
            "--seq-aggregator clip needs a clip model that describes a whole clip (a sidecar with clip.output = descriptor, e.g. `vgloc models build timesformer-b16`); model {} has none",
            card.name
        ),
        (SeqAggregator::Clip, Some(_)) | (_, None) => Ok(()),
        (other, Some(f)) => bail!(
            "model {} returns one descriptor per clip of {f} frames: it cannot make {other} descriptors; use --seq-aggregator clip",
            card.name
        ),
    }
}

/// [`check_aggregator`] for a pipeline.
pub fn check_pipeline(pipeline: &Pipeline, kind: SeqAggregator) -> Result<()> {
    check_aggregator(&pipeline.config.model.card, kind)
}

/// Checks that sequences of `len` frames fit a `clip` model's F.
pub fn check_len(card: &ModelCard, len: usize) -> Result<()> {
    if let Some(f) = clip_frames(card) {
        ensure!(
            len == f,
            "model {} takes clips of exactly {f} frames (its sidecar's clip.frames), but the sequences have {len}: use --seq-len {f} (or rebuild the model with --frames {len})",
            card.name
        );
    }
    Ok(())
}

/// Describes one clip of decoded frames (in the given order).
pub fn describe_clip(pipeline: &Pipeline, frames: &[RgbImage]) -> Result<Vec<f32>> {
    let card = &pipeline.config.model.card;
    check_len(card, frames.len())?;
    let p = pipeline.backbone().preprocess();
    let mut input = vec![0f32; p.input_len() * frames.len()];
    for (slot, img) in input.chunks_exact_mut(p.input_len()).zip(frames) {
        p.write_tensor(img, slot);
    }
    let out = pipeline.backbone().run(&input, frames.len())?;
    ensure!(
        out.len() == 1,
        "the clip model gave {} outputs for one clip",
        out.len()
    );
    pipeline.finish(&out[0])
}

/// Describes `units` (each a list of indices into `paths`, in the order the model sees
/// them), one clip each; returns one descriptor per unit.
pub fn describe_units(
    pipeline: &Pipeline,
    paths: &[PathBuf],
    units: &[Vec<usize>],
    opts: &ExtractOptions,
) -> Result<Vec<Vec<f32>>> {
    let card = &pipeline.config.model.card;
    let f = match clip_frames(card) {
        Some(f) => f,
        None => bail!("model {} is no clip descriptor model", card.name),
    };
    for u in units {
        check_len(card, u.len())?;
    }
    let flat: Vec<PathBuf> = units
        .iter()
        .flat_map(|u| u.iter().map(|&i| paths[i].clone()))
        .collect();
    // One clip per backbone call: the runs (and the decoding) still go in parallel.
    let eo = ExtractOptions {
        batch_size: f,
        ..opts.clone()
    };
    let mut out = Vec::with_capacity(units.len());
    for_each_output(pipeline.backbone().as_ref(), &flat, &eo, |_, o| {
        out.push(pipeline.finish(&o)?);
        Ok(())
    })?;
    ensure!(
        out.len() == units.len(),
        "the clip model gave {} descriptors for {} clips",
        out.len(),
        units.len()
    );
    Ok(out)
}

/// [`super::build_sequence_database`] for `clip`: one database row per window, its
/// descriptor the model's over the window's frames.
pub fn build_clip_database(
    model_path: &Path,
    card: ModelCard,
    seqs: Sequences,
    window: &WindowOptions,
    opts: &BuildOptions,
) -> Result<SeqDatabase> {
    ensure!(
        opts.pca_dim.is_none(),
        "--pca is not supported with sequences yet"
    );
    check_aggregator(&card, SeqAggregator::Clip)?;
    check_len(&card, window.len)?;
    check_same_zone(&seqs.frames)?;
    let paths: Vec<PathBuf> = seqs.frames.iter().map(|r| r.path.clone()).collect();
    // A descriptor model: nothing is fitted, no image is run here.
    let pipeline = fitted_pipeline(model_path, card, &paths, opts)?;
    let eo = ExtractOptions {
        progress: "clips".into(),
        ..opts.extract.clone()
    };
    let descs = describe_units(&pipeline, &paths, &seqs.windows, &eo)?;
    let dim = descs.first().map_or(0, Vec::len);
    let records = (0..seqs.windows.len())
        .map(|i| seqs.centre(i).clone())
        .collect();
    let db = assemble(pipeline.config, opts.metric, dim, records, descs.concat())?;
    let seq = SeqMeta {
        aggregator: SeqAggregator::Clip,
        window: window.clone(),
        frames: seqs.frames,
        sequences: seqs.windows,
        layer: None,
        db_order: None,
    };
    Ok(SeqDatabase { db, seq })
}
