//! Sequence descriptors from the frames' backbone outputs:
//!
//! - `seqvlad`: the pipeline's NetVLAD run once over the local features of all F frames
//!   together (a 1×(F·H·W) map), so the soft assignments and residual sums cover every
//!   location of the sequence; K·C dimensions for any F, and F = 1 is NetVLAD itself.
//! - `cat`: the per-frame descriptors (any single-image aggregator) concatenated in frame
//!   order, then L2-normalised; F·D dimensions, order-sensitive.
//! - `mean`: the average of the per-frame descriptors, L2-normalised; D dimensions.
//!
//! NetVLAD is order-free in exact arithmetic, but its float sums over locations are not
//! associative; SeqVLAD therefore concatenates the frames in a canonical order (by the bits
//! of their feature maps), so that a reversed or shuffled sequence gives the very same bits.

use super::layers::SeqLayer;
use super::order::{reorder, Reorder};
use super::windows::Sequences;
use super::{SeqAggregator, SeqDatabase, SeqMeta};
use crate::aggregate::{l2_normalize, Aggregator, AggregatorKind};
use crate::dataset::check_same_zone;
use crate::model::{BackboneOutput, FeatureMap, ModelCard, OutputKind};
use crate::query::build::{assemble, fitted_pipeline, BuildOptions};
use crate::query::extract::{for_each_output, ExtractOptions};
use crate::query::Pipeline;
use crate::trainable::Layer;
use anyhow::{bail, ensure, Context, Result};
use image::RgbImage;
use std::cmp::Ordering;
use std::path::{Path, PathBuf};

/// What a sequence descriptor needs from one frame.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameData {
    /// The backbone's feature map (SeqVLAD).
    Map(FeatureMap),
    /// The frame's single-image descriptor (CAT, mean).
    Descriptor(Vec<f32>),
}

/// Checks that `pipeline` can make `kind` descriptors.
pub fn check_pipeline(pipeline: &Pipeline, kind: SeqAggregator) -> Result<()> {
    super::clip::check_pipeline(pipeline, kind)?;
    if kind == SeqAggregator::Seqvlad {
        ensure!(
            pipeline.config.model.card.output == OutputKind::FeatureMap,
            "seqvlad needs a model that outputs feature maps"
        );
        ensure!(
            matches!(pipeline.config.aggregator, Some(Aggregator::Netvlad(_))),
            "seqvlad runs the pipeline's NetVLAD over all frames: build with --aggregator netvlad (this pipeline has {})",
            pipeline
                .config
                .aggregator
                .as_ref()
                .map_or("no aggregator".into(), |a| a.label())
        );
    }
    Ok(())
}

/// Turns one backbone output into what `kind` keeps per frame.
pub fn frame_data(
    pipeline: &Pipeline,
    kind: SeqAggregator,
    out: BackboneOutput,
) -> Result<FrameData> {
    Ok(match (kind, out) {
        (SeqAggregator::Seqvlad, BackboneOutput::FeatureMap(fm)) => FrameData::Map(fm),
        (SeqAggregator::Seqvlad, BackboneOutput::Descriptor(_)) => {
            bail!("seqvlad needs feature maps, but the model outputs descriptors")
        }
        (_, out) => FrameData::Descriptor(pipeline.finish(&out)?),
    })
}

/// Runs the backbone over `paths` and keeps each frame's [`FrameData`].
pub fn extract_frames(
    pipeline: &Pipeline,
    kind: SeqAggregator,
    paths: &[PathBuf],
    opts: &ExtractOptions,
) -> Result<Vec<FrameData>> {
    check_pipeline(pipeline, kind)?;
    let mut out = Vec::with_capacity(paths.len());
    for_each_output(pipeline.backbone().as_ref(), paths, opts, |_, o| {
        out.push(frame_data(pipeline, kind, o)?);
        Ok(())
    })?;
    Ok(out)
}

/// Total order of feature maps by shape, then by the bits of their values.
fn bit_order(a: &FeatureMap, b: &FeatureMap) -> Ordering {
    (a.channels, a.height, a.width)
        .cmp(&(b.channels, b.height, b.width))
        .then_with(|| {
            a.data
                .iter()
                .map(|v| v.to_bits())
                .cmp(b.data.iter().map(|v| v.to_bits()))
        })
}

/// The 1×(ΣHW) map holding every location of `maps` (all with the same channels).
pub fn concat_maps(maps: &[&FeatureMap]) -> Result<FeatureMap> {
    ensure!(!maps.is_empty(), "a sequence needs at least one frame");
    let c = maps[0].channels;
    ensure!(
        maps.iter().all(|m| m.channels == c),
        "frames disagree on feature channels"
    );
    let total: usize = maps.iter().map(|m| m.locations()).sum();
    let mut data = Vec::with_capacity(c * total);
    for ch in 0..c {
        for m in maps {
            let hw = m.locations();
            data.extend_from_slice(&m.data[ch * hw..(ch + 1) * hw]);
        }
    }
    Ok(FeatureMap {
        channels: c,
        height: 1,
        width: total,
        data,
        token: None,
    })
}

/// The map SeqVLAD aggregates: the frames' maps after `layer`'s non-local blocks when it
/// has them, all locations in one [`concat_maps`] map.
pub fn seqvlad_map(layer: Option<&SeqLayer>, maps: &[&FeatureMap]) -> Result<FeatureMap> {
    match layer {
        None => concat_maps(maps),
        Some(SeqLayer::NonLocal(nl)) => concat_maps(&nl.apply(maps)?.iter().collect::<Vec<_>>()),
        Some(other) => bail!(
            "seqvlad takes non-local blocks, not a {} layer",
            other.label()
        ),
    }
}

/// The descriptor of one sequence from its frames' data, in the given frame order; `layer`
/// is the trained layer of `fc` and `transformer`, or `seqvlad`'s non-local blocks.
pub fn sequence_descriptor(
    pipeline: &Pipeline,
    kind: SeqAggregator,
    layer: Option<&SeqLayer>,
    frames: &[&FrameData],
) -> Result<Vec<f32>> {
    ensure!(!frames.is_empty(), "a sequence needs at least one frame");
    if kind == SeqAggregator::Seqvlad {
        let mut maps = frames
            .iter()
            .map(|f| match f {
                FrameData::Map(m) => Ok(m),
                FrameData::Descriptor(_) => bail!("seqvlad needs the frames' feature maps"),
            })
            .collect::<Result<Vec<_>>>()?;
        maps.sort_by(|a, b| bit_order(a, b));
        let all = seqvlad_map(layer, &maps)?;
        return pipeline.finish(&BackboneOutput::FeatureMap(all));
    }
    let descs = frames
        .iter()
        .map(|f| match f {
            FrameData::Descriptor(d) => Ok(d.as_slice()),
            FrameData::Map(_) => bail!("{kind} needs the frames' descriptors"),
        })
        .collect::<Result<Vec<_>>>()?;
    combine_descriptors(kind, layer, &descs)
}

/// `cat`, `mean`, `fc` or `transformer` over the frames' single-image descriptors, in frame
/// order (what training describes a sequence with, too).
pub fn combine_descriptors(
    kind: SeqAggregator,
    layer: Option<&SeqLayer>,
    descs: &[&[f32]],
) -> Result<Vec<f32>> {
    ensure!(!descs.is_empty(), "a sequence needs at least one frame");
    let d = descs[0].len();
    ensure!(
        descs.iter().all(|x| x.len() == d),
        "frames disagree on descriptor size"
    );
    let mut v = match kind {
        SeqAggregator::Seqvlad => bail!("seqvlad aggregates feature maps, not descriptors"),
        SeqAggregator::Cat => descs.concat(),
        SeqAggregator::Mean => {
            let mut m = vec![0f32; d];
            for x in descs {
                m.iter_mut().zip(*x).for_each(|(a, b)| *a += b);
            }
            m
        }
        SeqAggregator::Fc | SeqAggregator::Transformer => {
            let layer = layer.with_context(|| {
                format!("{kind} needs its trained layer (`vgloc train --seq-len F --seq-aggregator {kind}`)")
            })?;
            return layer.forward(descs);
        }
        SeqAggregator::Clip => bail!("clip descriptors come from the model over the whole clip"),
    };
    l2_normalize(&mut v);
    Ok(v)
}

/// Describes a sequence of decoded frames (in the given order) with `pipeline`: the entry
/// point for a service's `/localize-seq`.
pub fn describe_sequence(
    pipeline: &Pipeline,
    kind: SeqAggregator,
    layer: Option<&SeqLayer>,
    frames: &[RgbImage],
) -> Result<Vec<f32>> {
    ensure!(!frames.is_empty(), "a sequence needs at least one frame");
    check_pipeline(pipeline, kind)?;
    if kind == SeqAggregator::Clip {
        return super::clip::describe_clip(pipeline, frames);
    }
    let p = pipeline.backbone().preprocess();
    let mut input = vec![0f32; p.input_len() * frames.len()];
    for (slot, img) in input.chunks_exact_mut(p.input_len()).zip(frames) {
        p.write_tensor(img, slot);
    }
    let data = pipeline
        .backbone()
        .run(&input, frames.len())?
        .into_iter()
        .map(|o| frame_data(pipeline, kind, o))
        .collect::<Result<Vec<_>>>()?;
    sequence_descriptor(pipeline, kind, layer, &data.iter().collect::<Vec<_>>())
}

/// How a sequence database describes its rows.
#[derive(Debug, Clone)]
pub struct SeqHead {
    /// The sequence aggregator.
    pub aggregator: SeqAggregator,
    /// Its trained layer (`fc`, `transformer`, `seqvlad`'s non-local blocks).
    pub layer: Option<SeqLayer>,
    /// Describe each database sequence's frames in this order instead of their own
    /// (Table 6.11's experiment; shuffles are seeded by the aggregator's seed).
    pub db_order: Option<Reorder>,
}

impl From<SeqAggregator> for SeqHead {
    /// An aggregator without a trained layer, the database's own frame order.
    fn from(aggregator: SeqAggregator) -> Self {
        SeqHead {
            aggregator,
            layer: None,
            db_order: None,
        }
    }
}

/// Builds a sequence database: fits the per-frame aggregator on the frames (NetVLAD for
/// `seqvlad`), describes every frame once, then every window; one database row per window,
/// recorded by its centre frame, with the frames of each row in the [`SeqMeta`].
pub fn build_sequence_database(
    model_path: &Path,
    card: ModelCard,
    seqs: Sequences,
    head: SeqHead,
    window: &super::WindowOptions,
    opts: &BuildOptions,
) -> Result<SeqDatabase> {
    let kind = head.aggregator;
    if kind == SeqAggregator::Clip {
        ensure!(
            head.db_order.is_none() && head.layer.is_none(),
            "--seq-db-order and a trained sequence layer do not apply to --seq-aggregator clip"
        );
        return super::clip::build_clip_database(model_path, card, seqs, window, opts);
    }
    super::clip::check_aggregator(&card, kind)?;
    match (&head.layer, kind.needs_layer()) {
        (None, true) => bail!(
            "--seq-aggregator {kind} is a trained layer: train it with `vgloc train --seq-len {} --seq-aggregator {kind}` and pass the head file with --head",
            window.len
        ),
        (Some(l), _) => l.fits(kind, window.len, "--seq-len sequences")?,
        (None, false) => {}
    }
    ensure!(
        opts.pca_dim.is_none(),
        "--pca is not supported with sequences yet"
    );
    if kind == SeqAggregator::Seqvlad {
        ensure!(
            opts.aggregator.kind == AggregatorKind::Netvlad,
            "--seq-aggregator seqvlad needs --aggregator netvlad (got {})",
            opts.aggregator.kind
        );
    }
    check_same_zone(&seqs.frames)?;
    // The per-frame aggregator is fitted exactly as `query::build::build_database` does
    // on the same frames (same image and location draws), so that F = 1 reproduces
    // single-image NetVLAD.
    let paths: Vec<PathBuf> = seqs.frames.iter().map(|r| r.path.clone()).collect();
    let pipeline = fitted_pipeline(model_path, card, &paths, opts)?;
    let eo = ExtractOptions {
        progress: "frames".into(),
        ..opts.extract.clone()
    };
    let frames = extract_frames(&pipeline, kind, &paths, &eo)?;
    let mut descriptors = Vec::new();
    let mut dim = 0;
    for (i, w) in seqs.windows.iter().enumerate() {
        let w = match head.db_order {
            Some(order) => reorder(w, order, opts.aggregator.seed, i),
            None => w.clone(),
        };
        let d = sequence_descriptor(
            &pipeline,
            kind,
            head.layer.as_ref(),
            &w.iter().map(|&i| &frames[i]).collect::<Vec<_>>(),
        )?;
        dim = d.len();
        descriptors.extend(d);
    }
    let records = (0..seqs.windows.len())
        .map(|i| seqs.centre(i).clone())
        .collect();
    let db = assemble(pipeline.config, opts.metric, dim, records, descriptors)?;
    let seq = SeqMeta {
        aggregator: kind,
        window: window.clone(),
        frames: seqs.frames,
        sequences: seqs.windows,
        layer: head.layer,
        db_order: head.db_order.filter(|o| *o != Reorder::Normal),
    };
    Ok(SeqDatabase { db, seq })
}

#[cfg(test)]
mod tests;
