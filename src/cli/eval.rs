//! `vgloc eval`: Recall@N of a query folder against a database.

use super::args::{aggregator_spec, AggregatorArgs, DatasetArgs, PreprocessArgs, SeqEvalArgs};
use crate::dataset::{load_images, Role};
use crate::eval::pictures::{write_pictures, PictureOptions};
use crate::eval::run::{evaluate_near, EvalOptions, Evaluation};
use crate::eval::{parse_recall_list, write_predictions, DEFAULT_THRESHOLD_M};
use crate::index::{Database, Metric, SearchParams};
use crate::query::build::{build_database, BuildOptions};
use crate::query::test_time::{TestMethod, TestTimeOptions, DEFAULT_MAJORITY_WEIGHT};
use crate::query::Pipeline;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

/// `vgloc eval` arguments.
#[derive(Debug, Clone, Args)]
pub struct EvalArgs {
    /// Database file written by `vgloc index`, or a Milvus collection
    /// `milvus://HOST:PORT/COLLECTION`.
    #[arg(long, required_unless_present = "database")]
    pub db: Option<PathBuf>,
    /// Database images instead of --db: described in memory with --model and --head (or
    /// the --aggregator flags), searched exactly; nothing is written.
    #[arg(long, conflicts_with = "db", requires = "model")]
    pub database: Option<PathBuf>,
    /// A trained or imported head for --database (instead of --aggregator).
    #[arg(
        long,
        value_name = "HEAD",
        requires = "database",
        conflicts_with = "aggregator"
    )]
    pub head: Option<PathBuf>,
    #[command(flatten)]
    pub preprocess: PreprocessArgs,
    #[command(flatten)]
    pub aggregator: AggregatorArgs,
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
    /// Use this model file instead of the path recorded in the database (same hash
    /// required); with --database, the model that describes both sides.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Write prediction pictures here: each query beside its top predictions, framed green
    /// (positive) or red, with a text file of the paths (VPR-methods-evaluation's).
    #[arg(long, value_name = "DIR")]
    pub pictures: Option<PathBuf>,
    /// Predictions in each picture.
    #[arg(long, value_name = "K", default_value_t = 5)]
    pub pictures_top: usize,
    /// Pictures of at most this many queries (the first ones).
    #[arg(long, value_name = "N", default_value_t = 100)]
    pub pictures_limit: usize,
    /// Pictures of the queries whose first prediction is wrong only.
    #[arg(long)]
    pub pictures_only_wrong: bool,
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

impl EvalArgs {
    /// The `--db` path (empty with `--database`, which no path test matches).
    pub fn db_path(&self) -> &Path {
        self.db.as_deref().unwrap_or(Path::new(""))
    }

    /// Refuses the flags that only an in-memory database (--database) uses, given with --db.
    pub fn check_in_memory_flags(&self) -> Result<()> {
        if self.database.is_none()
            && (self.aggregator.aggregator.is_some() || self.preprocess.resize.is_some())
        {
            bail!("--aggregator and --resize describe a database in memory: they need --database DIR (a --db file keeps its own)");
        }
        if self.database.is_some() && (self.seq.mode.is_some() || self.seq.window.seq_len.is_some())
        {
            bail!("sequence evaluations need a sequence database file (--db), not --database");
        }
        Ok(())
    }

    /// The selection of prediction pictures, when asked for.
    fn pictures(&self) -> Option<(&Path, PictureOptions)> {
        let opts = PictureOptions {
            top_k: self.pictures_top,
            limit: self.pictures_limit,
            only_wrong: self.pictures_only_wrong,
        };
        self.pictures.as_deref().map(|d| (d, opts))
    }
}

/// `vgloc eval --db milvus://...`: Recall@N through the collection (hard_resize queries;
/// no predictions CSV), printed and optionally written as JSON.
pub fn run_on_engine(a: EvalArgs) -> Result<()> {
    let opts = options(&a)?;
    a.check_in_memory_flags()?;
    if a.test_method != TestMethod::HardResize || a.predictions.is_some() || a.pictures.is_some() {
        bail!("with a Milvus database, vgloc eval takes --test-method hard_resize and no --predictions or --pictures");
    }
    let store = crate::index::open_store(a.db_path())?;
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
    a.check_in_memory_flags()?;
    let load_queries = || load_images(&a.queries, Role::Queries, &a.dataset.load());
    let (db, queries, model) = match (&a.database, &a.model) {
        // Queries first: a typo in their folder fails before the database is described.
        (Some(dir), Some(model)) => {
            let queries = load_queries()?;
            (in_memory_database(&a, dir, model)?, queries, None)
        }
        _ => {
            let db = Database::load(a.db_path())?;
            (db, load_queries()?, a.model.as_deref())
        }
    };
    let pipeline = Pipeline::open_with(db.meta.pipeline.clone(), model, &opts.extract.runtime)?;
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
    if let Some((dir, opts)) = a.pictures() {
        let n = write_pictures(
            dir,
            &queries,
            &db.meta.records,
            &ev.results,
            &ev.positives,
            opts,
        )?;
        eprintln!("wrote {n} prediction pictures to {}", dir.display());
    }
    Ok(ev)
}

/// `--database DIR` described with `--model` and `--head` or the aggregator flags, as
/// `vgloc index` would (exact search), held in memory only.
fn in_memory_database(a: &EvalArgs, dir: &Path, model: &Path) -> Result<Database> {
    let card = a.preprocess.card_for(model)?;
    let records = load_images(dir, Role::Database, &a.dataset.load())?;
    let opts = BuildOptions {
        aggregator: aggregator_spec(&a.aggregator, a.head.as_deref(), model, &card)?,
        pca_dim: a.aggregator.pca,
        metric: Metric::InnerProduct,
        extract: a.dataset.extract("database")?,
    };
    let db = build_database(model, card, records, &opts)?;
    eprintln!(
        "described {} database images in memory (dim {})",
        db.len(),
        db.meta.dim
    );
    Ok(db)
}
