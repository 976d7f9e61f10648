//! `vgloc eval`: Recall@N of a query folder against a database.

use super::args::{DatasetArgs, SeqEvalArgs};
use crate::dataset::{load_images, Role};
use crate::eval::run::{evaluate_near, EvalOptions, Evaluation};
use crate::eval::{parse_recall_list, write_predictions, DEFAULT_THRESHOLD_M};
use crate::index::{Database, SearchParams};
use crate::query::test_time::{TestMethod, TestTimeOptions, DEFAULT_MAJORITY_WEIGHT};
use crate::query::Pipeline;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::PathBuf;

/// `vgloc eval` arguments.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// Database file written by `vgloc index`.
    #[arg(long)]
    pub db: PathBuf,
    /// Query images: a dataset root, a split folder or a bare folder.
    #[arg(long)]
    pub queries: PathBuf,
    /// Positive radius in metres.
    #[arg(long, default_value_t = DEFAULT_THRESHOLD_M)]
    pub threshold: f64,
    /// N values of Recall@N, comma-separated.
    #[arg(long, default_value = "1,5,10,20")]
    pub recall: String,
    /// Write the results as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Write per-query predictions as CSV.
    #[arg(long, value_name = "OUT.csv")]
    pub predictions: Option<PathBuf>,
    /// Use this model file instead of the path recorded in the database (same hash required).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Inverted lists visited per query (IVF / IMI indexes).
    #[arg(long, default_value_t = SearchParams::default().nprobe)]
    pub nprobe: usize,
    /// Candidate list size of the HNSW search.
    #[arg(long, default_value_t = SearchParams::default().ef_search)]
    pub ef_search: usize,
    /// Test-time method of the queries (thesis §4.7): hard_resize, single_query,
    /// central_crop, five_crops, nearest_crop, majority_voting. The database is unaffected.
    #[arg(long, default_value = "hard_resize")]
    pub test_method: TestMethod,
    /// Distance decrease per vote of majority_voting (DVGB's --majority_weight).
    #[arg(long, default_value_t = DEFAULT_MAJORITY_WEIGHT)]
    pub majority_weight: f32,
    /// Geographic prior: rank only database images within this many metres of each
    /// query's own geotag (as a GPS fix of that accuracy would).
    #[arg(long, value_name = "METRES")]
    pub near_radius: Option<f64>,
    #[command(flatten)]
    pub dataset: DatasetArgs,
    #[command(flatten)]
    pub seq: SeqEvalArgs,
}

/// `vgloc eval --db milvus://...`: Recall@N through the collection (hard_resize queries;
/// no predictions CSV), printed and optionally written as JSON.
pub fn run_on_engine(a: EvalArgs) -> Result<()> {
    let opts = options(&a)?;
    if a.test_method != TestMethod::HardResize || a.predictions.is_some() {
        bail!("with a Milvus database, vgloc eval takes --test-method hard_resize and no --predictions");
    }
    let store = crate::index::open_store(&a.db)?;
    let queries = load_images(&a.queries, Role::Queries, &a.dataset.load())?;
    let pipeline = Pipeline::open_with(
        store.facts().pipeline,
        a.model.as_deref(),
        &opts.extract.runtime,
    )?;
    let params = SearchParams {
        nprobe: a.nprobe,
        ef_search: a.ef_search,
    };
    let report = crate::eval::store::evaluate_store(
        store.as_ref(),
        &pipeline,
        &queries,
        &opts.recall_at,
        opts.threshold_m,
        &opts.extract,
        &params,
        a.near_radius,
    )?;
    out!("{}", report.table())?;
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&report)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The checked options of `a`.
fn options(a: &EvalArgs) -> Result<EvalOptions> {
    if !(a.threshold.is_finite() && a.threshold > 0.0) {
        bail!(
            "--threshold must be a positive number of metres (got {})",
            a.threshold
        );
    }
    if let Some(r) = a.near_radius {
        if !(r.is_finite() && r > 0.0) {
            bail!("--near-radius must be a positive number of metres (got {r})");
        }
    }
    if !(a.majority_weight.is_finite() && a.majority_weight >= 0.0) {
        bail!("--majority-weight must be ≥ 0 (got {})", a.majority_weight);
    }
    Ok(EvalOptions {
        threshold_m: a.threshold,
        recall_at: parse_recall_list(&a.recall)?,
        extract: a.dataset.extract("queries")?,
    })
}

/// Runs `vgloc eval`, printing the table on stdout.
pub fn run(a: EvalArgs) -> Result<Evaluation> {
    let opts = options(&a)?;
    let db = Database::load(&a.db)?;
    let queries = load_images(&a.queries, Role::Queries, &a.dataset.load())?;
    let pipeline = Pipeline::open_with(
        db.meta.pipeline.clone(),
        a.model.as_deref(),
        &opts.extract.runtime,
    )?;
    let params = SearchParams {
        nprobe: a.nprobe,
        ef_search: a.ef_search,
    };
    let tt = TestTimeOptions {
        method: a.test_method,
        majority_weight: a.majority_weight,
    };
    let ev = evaluate_near(&db, &pipeline, &queries, &opts, &params, &tt, a.near_radius)?;
    out!("{}", ev.full().table())?;
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&ev.full())?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &a.predictions {
        write_predictions(path, &queries, &db.meta.records, &ev.results, &ev.positives)?;
    }
    Ok(ev)
}
