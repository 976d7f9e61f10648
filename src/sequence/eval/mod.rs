//! Evaluation of sequence retrieval (thesis §5.1):
//!
//! - `seq2seq`: query sequences against database sequences;
//! - `im2seq`: single query images against database sequences;
//! - `seq2im`: query sequences against a single-image database.
//!
//! A database row (sequence or image) is a positive for a query (sequence or image) when any
//! of its frames is a positive of any query frame: within the distance threshold (25 m), or
//! listed by a ground truth such as VPR-Bench's. `--order reverse|shuffle` reorders the
//! frames of each query sequence before describing it, on the same database.

mod positives;
pub use positives::{frame_positives, unit_positives};

use super::descriptors::{extract_frames, sequence_descriptor};
pub use super::order::{reorder, Reorder};
use super::windows::{build_sequences, Sequences, WindowOptions};
use super::{SeqAggregator, SeqMeta};
use crate::dataset::ImageRecord;
use crate::eval::{recall_at, Protocol};
use crate::index::{Database, SearchParams};
use crate::query::extract::ExtractOptions;
use crate::query::Pipeline;
use crate::trainable::Layer;
use anyhow::{bail, ensure, Result};
use serde::Serialize;
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

named_enum! {
    /// What is matched against what.
    EvalMode("evaluation mode") {
        /// Query sequences vs database sequences.
        Seq2Seq = "seq2seq",
        /// Single query images vs database sequences.
        Im2Seq = "im2seq",
        /// Query sequences vs single database images.
        Seq2Im = "seq2im",
    }
}

/// Where the frame-level positives come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Truth {
    /// Database frames within this many metres of the query frame.
    Radius(f64),
    /// Query file name → positive database file names (e.g. VPR-Bench's ground truth).
    Lists(BTreeMap<String, Vec<String>>),
}

/// Evaluation settings.
#[derive(Debug, Clone)]
pub struct SeqEvalOptions {
    /// What is matched against what.
    pub mode: EvalMode,
    /// Frame order of the query sequences.
    pub order: Reorder,
    /// Seed of `Reorder::Shuffle`.
    pub seed: u64,
    /// Frame-level positives.
    pub truth: Truth,
    /// N values of Recall@N.
    pub recall_at: Vec<usize>,
    /// Extraction of the query frames.
    pub extract: ExtractOptions,
    /// How query frames are cut into sequences (seq2seq, seq2im).
    pub window: WindowOptions,
    /// Sequence aggregator of the queries: for a sequence database it must be the
    /// database's (`None`: take it); for seq2im it defaults to `seqvlad`.
    pub aggregator: Option<SeqAggregator>,
    /// Search knobs.
    pub params: SearchParams,
}

/// The machine-readable result (`eval --json`). Its own type rather than
/// [`crate::eval::EvalReport`], whose single-image fields do not all apply.
#[derive(Debug, Clone, Serialize)]
pub struct SeqEvalReport {
    /// The mode.
    pub mode: EvalMode,
    /// Query frame order.
    pub order: Reorder,
    /// Sequence aggregator.
    pub seq_aggregator: SeqAggregator,
    /// Frames per query unit.
    pub query_frames: usize,
    /// Frames per database row.
    pub database_frames: usize,
    /// Recall@N in percent, keyed by N.
    pub recall_at: BTreeMap<String, f64>,
    /// Query sequences (or images, im2seq).
    pub num_queries: usize,
    /// Database rows (sequences, or images for seq2im).
    pub num_database: usize,
    /// Query units with no positive row.
    pub queries_without_positives: usize,
    /// Positive radius in metres; `None` when a ground-truth list decides.
    pub threshold_m: Option<f64>,
    /// Descriptor dimension.
    pub descriptor_dim: usize,
    /// Wall time of query description per query unit.
    pub extraction_ms_per_query: f64,
    /// Wall time of the search per query unit.
    pub matching_ms_per_query: f64,
    /// RAM held by the database index.
    pub db_memory_bytes: usize,
    /// Model name.
    pub model: String,
    /// Per-frame aggregator of the pipeline.
    pub aggregator: String,
    /// The trained sequence layer (`fc`, `transformer`, `seqvlad`'s non-local blocks) and
    /// its parameters.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seq_layer: Option<LayerCost>,
    /// How the frames were fed to the model, and which files (as single-image `eval`).
    pub protocol: Protocol,
}

/// A trained sequence layer in a report.
#[derive(Debug, Clone, Serialize)]
pub struct LayerCost {
    /// What it is (`SeqLayer::describe`).
    pub name: String,
    /// Its trained parameters.
    pub params: usize,
}

impl SeqEvalReport {
    /// A fixed-width table for terminals.
    pub fn table(&self) -> String {
        let layer = match &self.seq_layer {
            Some(l) => format!(" + {}, {} parameters", l.name, l.params),
            None => String::new(),
        };
        let mut s = format!(
            "{} · {}{layer} over {} · model {} · dim {}\n",
            self.mode, self.seq_aggregator, self.aggregator, self.model, self.descriptor_dim
        );
        s +=
            &format!(
            "{} queries of {} frame(s) (order {}) vs {} database rows of {} frame(s), positives {}",
            self.num_queries,
            self.query_frames,
            self.order,
            self.num_database,
            self.database_frames,
            self.threshold_m
                .map_or("from the ground truth lists".into(), |t| format!("within {t} m")),
        );
        if self.queries_without_positives > 0 {
            s += &format!(" ({} queries have none)", self.queries_without_positives);
        }
        s += "\n";
        let mut rows: Vec<(usize, f64)> = self
            .recall_at
            .iter()
            .map(|(n, v)| (n.parse().unwrap_or(usize::MAX), *v))
            .collect();
        rows.sort_by_key(|r| r.0);
        s += &rows
            .iter()
            .map(|(n, _)| format!("{:>7}", format!("R@{n}")))
            .collect::<String>();
        s += "\n";
        s += &rows
            .iter()
            .map(|(_, v)| format!("{:>7}", format!("{v:.1}")))
            .collect::<String>();
        s += &format!(
            "\nextraction {:.1} ms/query · matching {:.3} ms/query · database {:.2} MB\n",
            self.extraction_ms_per_query,
            self.matching_ms_per_query,
            self.db_memory_bytes as f64 / 1e6
        );
        s + &self.protocol.line()
    }
}

/// Everything an evaluation produced.
#[derive(Debug, Clone)]
pub struct SeqEvaluation {
    /// Summary.
    pub report: SeqEvalReport,
    /// Ranked database rows of each query unit.
    pub predictions: Vec<Vec<usize>>,
    /// Positive database rows of each query unit (ascending).
    pub positives: Vec<Vec<usize>>,
    /// The query units (sequences, or one frame each for im2seq).
    pub queries: Sequences,
}

/// Describes the query units, searches `db` and scores them. `seq` is the database's
/// [`SeqMeta`] (`None` for a single-image database, seq2im only).
pub fn evaluate_sequences(
    db: &Database,
    seq: Option<&SeqMeta>,
    pipeline: &Pipeline,
    query_frames: Vec<ImageRecord>,
    opts: &SeqEvalOptions,
) -> Result<SeqEvaluation> {
    let side = database_side(db, seq, opts)?;
    let (db_frames, db_rows, kind) = (side.frames, &side.rows[..], side.kind);
    let db_f = db_rows.first().map_or(1, Vec::len);
    let queries = match opts.mode {
        EvalMode::Im2Seq => Sequences::singletons(query_frames),
        _ => build_sequences(query_frames, &opts.window)?,
    };
    let qf = queries.windows.first().map_or(1, Vec::len);
    if kind == SeqAggregator::Clip {
        super::clip::check_len(&pipeline.config.model.card, qf)?;
    }
    if kind.fixed_frames() {
        let single_db = if seq.is_some() { db_f } else { 1 };
        ensure!(
            qf == single_db,
            "{kind} descriptors of {qf} query frames cannot be compared with {kind} descriptors of {single_db} database frames (dimensions differ: they are laid out per frame position): use seqvlad or mean, or the same sequence length"
        );
    }
    let layer = seq.and_then(|s| s.layer.as_ref());
    let paths: Vec<PathBuf> = queries.frames.iter().map(|r| r.path.clone()).collect();
    let t0 = Instant::now();
    let qdesc = describe_queries(
        pipeline,
        kind,
        layer,
        &paths,
        &queries.windows,
        opts,
        db.meta.dim,
    )?;
    let extraction = t0.elapsed();
    let k = opts.recall_at.iter().copied().max().unwrap_or(1);
    let t1 = Instant::now();
    let results = db.search_with(&qdesc, k, &opts.params)?;
    let matching = t1.elapsed();
    let predictions: Vec<Vec<usize>> = results
        .iter()
        .map(|r| r.iter().map(|n| n.index).collect())
        .collect();
    let fpos = frame_positives(db_frames, &queries.frames, &opts.truth)?;
    let positives = unit_positives(&fpos, &queries.windows, db_rows, db_frames.len());
    let recalls = recall_at(&predictions, &positives, &opts.recall_at);
    let nq = queries.windows.len().max(1) as f64;
    let report = SeqEvalReport {
        mode: opts.mode,
        order: opts.order,
        seq_aggregator: kind,
        query_frames: qf,
        database_frames: db_f,
        recall_at: opts
            .recall_at
            .iter()
            .zip(&recalls)
            .map(|(n, r)| (n.to_string(), *r))
            .collect(),
        num_queries: queries.windows.len(),
        num_database: db.len(),
        queries_without_positives: positives.iter().filter(|p| p.is_empty()).count(),
        threshold_m: match opts.truth {
            Truth::Radius(r) => Some(r),
            Truth::Lists(_) => None,
        },
        descriptor_dim: db.meta.dim,
        extraction_ms_per_query: extraction.as_secs_f64() * 1e3 / nq,
        matching_ms_per_query: matching.as_secs_f64() * 1e3 / nq,
        db_memory_bytes: db.memory_bytes(),
        model: pipeline.config.model.card.name.clone(),
        aggregator: pipeline
            .config
            .aggregator
            .as_ref()
            .map_or("none (model descriptor)".into(), |a| a.label()),
        seq_layer: layer.map(|l| LayerCost {
            name: l.label(),
            params: l.flat_params().len(),
        }),
        protocol: Protocol::of(&pipeline.config.model),
    };
    Ok(SeqEvaluation {
        report,
        predictions,
        positives,
        queries,
    })
}

/// What the queries are matched against: the database's frames, the frames of each row,
/// and the sequence aggregator the queries are described with.
struct DbSide<'a> {
    frames: &'a [ImageRecord],
    rows: Cow<'a, [Vec<usize>]>,
    kind: SeqAggregator,
}

/// The database side of `opts.mode`: a sequence database's sequences (its aggregator), or
/// for seq2im a single-image database's images as one-frame rows; refuses a mode that does
/// not fit the database.
fn database_side<'a>(
    db: &'a Database,
    seq: Option<&'a SeqMeta>,
    opts: &SeqEvalOptions,
) -> Result<DbSide<'a>> {
    Ok(match (opts.mode, seq) {
        (EvalMode::Seq2Seq | EvalMode::Im2Seq, Some(s)) => {
            if let Some(k) = opts.aggregator.filter(|k| *k != s.aggregator) {
                bail!(
                    "the database sequences are {} descriptors; queries cannot be described with {k}",
                    s.aggregator
                );
            }
            DbSide {
                frames: &s.frames,
                rows: Cow::Borrowed(&s.sequences),
                kind: s.aggregator,
            }
        }
        (EvalMode::Seq2Seq | EvalMode::Im2Seq, None) => bail!(
            "{} needs a sequence database (built with `vgloc index --seq-len F`); for a single-image database use --mode seq2im",
            opts.mode
        ),
        (EvalMode::Seq2Im, None) => DbSide {
            frames: &db.meta.records,
            rows: Cow::Owned((0..db.len()).map(|i| vec![i]).collect()),
            kind: opts.aggregator.unwrap_or(SeqAggregator::Seqvlad),
        },
        (EvalMode::Seq2Im, Some(_)) => bail!(
            "seq2im matches query sequences against single images, but this database holds sequences: use --mode seq2seq"
        ),
    })
}

/// The descriptors of the query `windows` (indices into `paths`), concatenated, each
/// window's frames in `opts.order`; each must have the database's `dim`.
fn describe_queries(
    pipeline: &Pipeline,
    kind: SeqAggregator,
    layer: Option<&super::layers::SeqLayer>,
    paths: &[PathBuf],
    windows: &[Vec<usize>],
    opts: &SeqEvalOptions,
    dim: usize,
) -> Result<Vec<f32>> {
    let units: Vec<Vec<usize>> = (windows.iter().enumerate())
        .map(|(i, unit)| reorder(unit, opts.order, opts.seed, i))
        .collect();
    let descs = if kind == SeqAggregator::Clip {
        super::clip::check_pipeline(pipeline, kind)?;
        super::clip::describe_units(pipeline, paths, &units, &opts.extract)?
    } else {
        let frames = extract_frames(pipeline, kind, paths, &opts.extract)?;
        (units.iter())
            .map(|order| {
                let unit: Vec<_> = order.iter().map(|&f| &frames[f]).collect();
                sequence_descriptor(pipeline, kind, layer, &unit)
            })
            .collect::<Result<Vec<_>>>()?
    };
    let mut qdesc = Vec::with_capacity(windows.len() * dim);
    for d in descs {
        ensure!(
            d.len() == dim,
            "query descriptors have {} dimensions, the database {}",
            d.len(),
            dim
        );
        qdesc.extend(d);
    }
    Ok(qdesc)
}

#[cfg(test)]
mod tests;
