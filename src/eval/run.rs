//! Evaluating a database against a query folder: describe queries, search, score.

use super::cost::cost_report;
use super::estimate::{estimate, Candidate, LocalizationReport, DEFAULT_ESTIMATE_K};
use super::{recall_at, EvalReport, FullReport, MethodReport};
use crate::dataset::{check_same_zone, positives_within, ImageRecord};
use crate::index::{Database, GeoPrior, Neighbor, SearchParams};
use crate::query::describe::describe_and_search_near;
use crate::query::extract::ExtractOptions;
use crate::query::test_time::{to_distance, TestMethod, TestTimeOptions};
use crate::query::Pipeline;
use anyhow::Result;
use std::path::PathBuf;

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
    /// Test method, localisation errors and costs.
    pub method: MethodReport,
}

impl Evaluation {
    /// The report and the method report as one (for `--json` and the table).
    pub fn full(&self) -> FullReport<'_> {
        FullReport {
            base: &self.report,
            method: &self.method,
        }
    }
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
    evaluate_with_method(
        db,
        pipeline,
        queries,
        opts,
        params,
        &TestTimeOptions::default(),
    )
}

/// As [`evaluate_with`], with a test-time method for the queries (thesis §4.7).
pub fn evaluate_with_method(
    db: &Database,
    pipeline: &Pipeline,
    queries: &[ImageRecord],
    opts: &EvalOptions,
    params: &SearchParams,
    tt: &TestTimeOptions,
) -> Result<Evaluation> {
    evaluate_near(db, pipeline, queries, opts, params, tt, None)
}

/// As [`evaluate_with_method`], with a geographic prior of `near_radius_m` around each
/// query's own geotag (a GPS fix of that accuracy): only database images within it are
/// ranked (`vgloc eval --near-radius`).
pub fn evaluate_near(
    db: &Database,
    pipeline: &Pipeline,
    queries: &[ImageRecord],
    opts: &EvalOptions,
    params: &SearchParams,
    tt: &TestTimeOptions,
    near_radius_m: Option<f64>,
) -> Result<Evaluation> {
    check_same_zone(db.meta.records.iter().chain(queries))?;
    let paths: Vec<PathBuf> = queries.iter().map(|r| r.path.clone()).collect();
    let k = opts.recall_at.iter().copied().max().unwrap_or(1);
    let priors: Option<Vec<GeoPrior>> = near_radius_m.map(|radius_m| {
        queries
            .iter()
            .map(|q| GeoPrior {
                east: q.tag.east,
                north: q.tag.north,
                radius_m,
            })
            .collect()
    });
    let run = describe_and_search_near(
        db,
        pipeline,
        &paths,
        k,
        params,
        &opts.extract,
        tt,
        priors.as_deref(),
    )?;
    let (results, extraction, matching) = (run.results, run.extraction, run.matching);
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
        model: pipeline.config.model.card.name.clone(),
        aggregator: pipeline
            .config
            .aggregator
            .as_ref()
            .map_or("none (model descriptor)".into(), |a| a.label())
            + &pipeline
                .config
                .pca
                .as_ref()
                .map_or(String::new(), |p| format!(" + pca({})", p.out_dim)),
    };
    let mut cost = cost_report(
        pipeline.model_path(),
        {
            let p = pipeline.backbone().preprocess();
            (p.height, p.width)
        },
        &run.runs,
        queries.len(),
        db,
    );
    let card = &pipeline.config.model.card;
    cost.head = match (&pipeline.config.aggregator, card.channels, card.stride) {
        (Some(agg), Some(c), Some(stride)) if stride > 0 => {
            let [h, w] = cost.input_size;
            Some(agg.cost(c, h.div_ceil(stride), w.div_ceil(stride)))
        }
        _ => None,
    };
    let method = MethodReport {
        runtime: pipeline.backbone().runtime().name().to_string(),
        test_method: tt.method.to_string(),
        majority_weight: (tt.method == TestMethod::MajorityVoting).then_some(tt.majority_weight),
        near_radius_m,
        localization: localization(db, queries, &results, opts.threshold_m),
        cost,
        protocol: super::Protocol::of(&pipeline.config.model),
    };
    Ok(Evaluation {
        report,
        results,
        positives,
        method,
    })
}

/// Top-1 and weighted position errors of every query (cluster radius = the threshold).
fn localization(
    db: &Database,
    queries: &[ImageRecord],
    results: &[Vec<Neighbor>],
    radius_m: f64,
) -> LocalizationReport {
    let metric = db.index().metric();
    let pairs: Vec<_> = queries
        .iter()
        .zip(results)
        .map(|(q, hits)| {
            let shortlist: Vec<Candidate> = hits
                .iter()
                .map(|h| {
                    let t = &db.meta.records[h.index].tag;
                    Candidate {
                        east: t.east,
                        north: t.north,
                        distance: to_distance(h.score, metric) as f64,
                    }
                })
                .collect();
            (
                estimate(&shortlist, DEFAULT_ESTIMATE_K, radius_m),
                (q.tag.east, q.tag.north),
            )
        })
        .collect();
    LocalizationReport::from_estimates(&pairs, DEFAULT_ESTIMATE_K, radius_m)
}
