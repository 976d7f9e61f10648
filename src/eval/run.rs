//! Evaluating a database against a query folder: describe queries, search, score.

use super::{recall_at, EvalReport};
use crate::dataset::{check_same_zone, positives_within, ImageRecord};
use crate::index::{Database, Neighbor, SearchParams};
use crate::query::extract::ExtractOptions;
use crate::query::Pipeline;
use anyhow::Result;
use std::path::PathBuf;
use std::time::Instant;

/// Evaluation settings.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Positive radius in metres.
    pub threshold_m: f64,
    /// N values of Recall@N.
    pub recall_at: Vec<usize>,
    /// Extraction settings for the queries.
    pub extract: ExtractOptions,
}

/// Everything an evaluation produced.
pub struct Evaluation {
    /// Summary.
    pub report: EvalReport,
    /// Top-max(N) neighbours of each query.
    pub results: Vec<Vec<Neighbor>>,
    /// Database positives of each query.
    pub positives: Vec<Vec<usize>>,
}

/// Describes `queries` with `pipeline`, searches `db` and computes Recall@N.
pub fn evaluate(
    db: &Database,
    pipeline: &Pipeline,
    queries: &[ImageRecord],
    opts: &EvalOptions,
) -> Result<Evaluation> {
    evaluate_with(db, pipeline, queries, opts, &SearchParams::default())
}

/// As [`evaluate`], with explicit search knobs (`nprobe`, `ef_search`).
pub fn evaluate_with(
    db: &Database,
    pipeline: &Pipeline,
    queries: &[ImageRecord],
    opts: &EvalOptions,
    params: &SearchParams,
) -> Result<Evaluation> {
    check_same_zone(db.meta.records.iter().chain(queries))?;
    let paths: Vec<PathBuf> = queries.iter().map(|r| r.path.clone()).collect();
    let t0 = Instant::now();
    let qdesc = pipeline.describe_paths(&paths, &opts.extract)?;
    let extraction = t0.elapsed();
    let k = opts.recall_at.iter().copied().max().unwrap_or(1);
    let t1 = Instant::now();
    let results = db.search_with(&qdesc, k, params)?;
    let matching = t1.elapsed();
    let positives = positives_within(&db.meta.records, queries, opts.threshold_m);
    let preds: Vec<Vec<usize>> = results
        .iter()
        .map(|r| r.iter().map(|n| n.index).collect())
        .collect();
    let recalls = recall_at(&preds, &positives, &opts.recall_at);
    let nq = queries.len().max(1) as f64;
    let report = EvalReport {
        recall_at: opts
            .recall_at
            .iter()
            .zip(&recalls)
            .map(|(n, r)| (n.to_string(), *r))
            .collect(),
        num_queries: queries.len(),
        num_database: db.len(),
        queries_without_positives: positives.iter().filter(|p| p.is_empty()).count(),
        threshold_m: opts.threshold_m,
        descriptor_dim: db.meta.dim,
        extraction_ms_per_image: extraction.as_secs_f64() * 1e3 / nq,
        matching_ms_per_query: matching.as_secs_f64() * 1e3 / nq,
        db_memory_bytes: db.memory_bytes(),
        model: db.meta.pipeline.model.card.name.clone(),
        aggregator: db
            .meta
            .pipeline
            .aggregator
            .as_ref()
            .map_or("none (model descriptor)".into(), |a| a.name())
            + &db
                .meta
                .pipeline
                .pca
                .as_ref()
                .map_or(String::new(), |p| format!(" + pca({})", p.out_dim)),
    };
    Ok(Evaluation {
        report,
        results,
        positives,
    })
}
