//! The runs that the sequence flags of `vgloc index` (`--seq-len F [--seq-stride S]
//! --seq-aggregator seqvlad|cat|mean|clip`) and `vgloc eval` (`--mode seq2seq|im2seq|seq2im
//! [--order normal|reverse|shuffle]`) trigger ([`crate::sequence`]); the flags themselves
//! are in [`super::args`].
//!
//! A folder with the VPR-Bench layout (`ref/`, `query/`, `ground_truth_new.npy`) is read as
//! such: `index --database ROOT` describes `ROOT/ref`, `eval --queries ROOT` reads
//! `ROOT/query` and takes its positives from the ground truth instead of distances.

use super::args::{aggregator_spec, IndexArgs};
use super::eval::EvalArgs;
use crate::dataset::{load_images, ImageRecord, Role};
use crate::eval::parse_recall_list;
use crate::index::{Database, IndexOptions, IndexSpec, SearchParams};
use crate::query::build::BuildOptions;
use crate::query::Pipeline;
use crate::sequence::descriptors::SeqHead;
use crate::sequence::eval::{evaluate_sequences, EvalMode, SeqEvalOptions, Truth};
use crate::sequence::vprbench::{is_vprbench, VprBench};
use crate::sequence::{
    build_sequence_database, build_sequences, load_sidecar, sidecar_path, SeqAggregator,
};
use anyhow::{bail, ensure, Context, Result};
use std::path::Path;
use std::time::Instant;

/// Whether `vgloc eval` is a sequence evaluation: `--mode` given, or the database has a
/// sequence sidecar.
pub fn is_seq_eval(a: &EvalArgs) -> bool {
    a.database.is_none() && (a.seq.mode.is_some() || sidecar_path(a.db_path()).is_file())
}

/// Removes the sequence sidecar of a database just rewritten as a single-image one, so
/// that `eval` does not take it for a sequence database.
pub fn remove_stale_sidecar(db: &Path) {
    let side = sidecar_path(db);
    if side.is_file() && std::fs::remove_file(&side).is_ok() {
        tracing::info!("removed the stale sequence sidecar {}", side.display());
    }
}

/// Database frames: VPR-Bench's `ref/`, or the geotagged images of the folder.
fn database_frames(dir: &Path, a: &IndexArgs) -> Result<Vec<ImageRecord>> {
    if is_vprbench(dir) {
        let d = VprBench::load(dir)?;
        eprintln!(
            "VPR-Bench layout: {} reference frames from {}",
            d.refs.len(),
            dir.join("ref").display()
        );
        return Ok(d.refs);
    }
    load_images(dir, Role::Database, &a.dataset.load())
}

/// `vgloc index --seq-len F ...`: a sequence database plus its sidecar.
pub fn run_index(a: IndexArgs) -> Result<Database> {
    let len = a.seq.window.seq_len.context("--seq-len is required")?;
    let window = a.seq.window.window(len);
    window.validate()?;
    let card = a.preprocess.card_for(&a.model)?;
    let trained = match &a.head {
        Some(h) => crate::train::file::HeadFile::load(h)?.sequence,
        None => None,
    };
    let kind: SeqAggregator = match (a.seq.seq_aggregator, &trained) {
        (Some(k), _) => k,
        (None, Some(t)) => t.aggregator,
        (None, None) => crate::sequence::clip::default_aggregator(&card),
    };
    let layer = match trained {
        Some(t) if kind.needs_layer() || t.layer.is_some() => {
            ensure!(
                t.aggregator == kind,
                "--head was trained with --seq-aggregator {}, not {kind}",
                t.aggregator
            );
            t.layer
        }
        _ => None,
    };
    let head = SeqHead {
        aggregator: kind,
        layer,
        db_order: a.seq.seq_db_order,
    };
    let index = IndexOptions {
        spec: a.index.parse::<IndexSpec>()?,
        shards: a.shards,
        seed: a.aggregator.seed,
    };
    ensure!(a.shards >= 1, "--shards must be at least 1");
    let frames = database_frames(&a.database, &a)?;
    let seqs = build_sequences(frames, &window)?;
    let opts = BuildOptions {
        // A whole-clip model's descriptor needs no aggregator: --aggregator may be left out.
        aggregator: if kind == SeqAggregator::Clip && a.aggregator.aggregator.is_none() {
            Default::default()
        } else {
            aggregator_spec(&a.aggregator, a.head.as_deref(), &a.model, &card)?
        },
        pca_dim: a.aggregator.pca,
        metric: a.metric,
        extract: a.dataset.extract("")?,
    };
    let t = Instant::now();
    let (nframes, routes) = (seqs.frames.len(), seqs.routes);
    let mut sdb = build_sequence_database(&a.model, card, seqs, head, &window, &opts)?;
    sdb.db = sdb.db.with_index(&index)?;
    sdb.save(&a.out)
        .with_context(|| format!("saving {}", a.out.display()))?;
    eprintln!(
        "indexed {} {kind} sequences ({}; {nframes} frames, {routes} routes; dim {}, {} × {} shards, {:.2} MB) in {:.1} s → {} (+ {})",
        sdb.db.len(),
        window.describe(),
        sdb.db.meta.dim,
        sdb.db.index_type(),
        sdb.db.shards(),
        sdb.db.memory_bytes() as f64 / 1e6,
        t.elapsed().as_secs_f64(),
        a.out.display(),
        sidecar_path(&a.out).display()
    );
    Ok(sdb.db)
}

/// `vgloc eval --mode ...`: sequence Recall@N, printed as a table.
pub fn run_eval(a: EvalArgs) -> Result<()> {
    a.check_in_memory_flags()?;
    if a.pictures.is_some() {
        bail!("--pictures is for single-image evaluations (a sequence database was given)");
    }
    if a.near_radius.is_some() {
        bail!("--near-radius is not available for sequence evaluations (single images only)");
    }
    if !(a.threshold.is_finite() && a.threshold > 0.0) {
        bail!(
            "--threshold must be a positive number of metres (got {})",
            a.threshold
        );
    }
    let db = Database::load(a.db_path())?;
    let seq = load_sidecar(a.db_path(), &db)?;
    let mode: EvalMode = match (a.seq.mode, &seq) {
        (Some(m), _) => m,
        (None, Some(_)) => EvalMode::Seq2Seq,
        (None, None) => bail!("--mode is needed for a single-image database (seq2im)"),
    };
    let len = match (a.seq.window.seq_len, &seq, mode) {
        (_, _, EvalMode::Im2Seq) => 1,
        (Some(f), _, _) => f,
        (None, Some(s), _) => s.window.len,
        (None, None, EvalMode::Seq2Im) => {
            bail!("seq2im needs --seq-len F for the query sequences")
        }
        // seq2seq on a single-image database: refused below, naming the cause.
        (None, None, _) => 1,
    };
    let (frames, truth) = if is_vprbench(&a.queries) {
        let d = VprBench::load(&a.queries)?;
        let truth = Truth::Lists(d.by_name());
        eprintln!(
            "VPR-Bench layout: {} query frames, positives from {}",
            d.queries.len(),
            a.queries
                .join(crate::sequence::vprbench::GROUND_TRUTH)
                .display()
        );
        (d.queries, truth)
    } else {
        (
            load_images(&a.queries, Role::Queries, &a.dataset.load())?,
            Truth::Radius(a.threshold),
        )
    };
    let opts = SeqEvalOptions {
        mode,
        order: a.seq.order,
        seed: a.seq.order_seed,
        truth,
        recall_at: parse_recall_list(&a.recall)?,
        extract: a.dataset.extract("queries")?,
        window: a.seq.window.window(len),
        aggregator: a.seq.seq_aggregator,
        params: SearchParams {
            nprobe: a.nprobe,
            ef_search: a.ef_search,
        },
    };
    let pipeline = Pipeline::open_with(
        db.meta.pipeline.clone(),
        a.model.as_deref(),
        &opts.extract.runtime,
    )?;
    let ev = evaluate_sequences(&db, seq.as_ref(), &pipeline, frames, &opts)?;
    out!("{}", ev.report.table())?;
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&ev.report)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    if a.predictions.is_some() {
        eprintln!("note: --predictions is not written for sequence evaluations yet");
    }
    Ok(())
}
