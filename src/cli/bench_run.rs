//! `vgloc bench run --grid GRID.toml --out DIR`: every combination of models × aggregators
//! × PCA dims × test methods × datasets, one row each with its exact configuration, the git
//! commit and the machine, written as JSON, CSV and a Markdown table. Rows are appended to
//! `DIR/results.jsonl` as they finish, so an interrupted run resumes where it stopped.

use crate::aggregate::{AggregatorKind, AggregatorSpec};
use crate::dataset::{load_images, LoadOptions, Role};
use crate::eval::run::{evaluate_with_method, EvalOptions};
use crate::eval::test_time::{TestMethod, TestTimeOptions, DEFAULT_MAJORITY_WEIGHT};
use crate::index::{Database, IndexOptions, IndexSpec, Metric, SearchParams};
use crate::model::ModelCard;
use crate::query::build::{build_database, BuildOptions};
use crate::query::extract::ExtractOptions;
use crate::query::Pipeline;
use anyhow::{ensure, Context, Result};
use clap::Args;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

mod report;
use report::write_all;

/// `vgloc bench run` arguments.
#[derive(Debug, Clone, Args)]
pub struct BenchRunArgs {
    /// The grid (TOML; paths in it are relative to its folder).
    #[arg(long, value_name = "GRID.toml")]
    pub grid: PathBuf,
    /// Output folder: results.jsonl (resume log), results.json, results.csv, results.md.
    #[arg(long)]
    pub out: PathBuf,
}

/// A backbone of the grid.
#[derive(Debug, Clone, Deserialize)]
pub struct GridModel {
    /// ONNX file with its sidecar.
    pub path: PathBuf,
    /// Input size `[H, W]` overriding the sidecar's.
    pub resize: Option<[usize; 2]>,
}

/// A dataset of the grid: a folder with `database/` and `queries/` (or a dataset root).
#[derive(Debug, Clone, Deserialize)]
pub struct GridDataset {
    /// Name in the tables.
    pub name: String,
    /// The folder.
    pub root: PathBuf,
}

fn default_aggregators() -> Vec<String> {
    vec!["gem".into()]
}
fn default_pca() -> Vec<usize> {
    vec![0]
}
fn default_specs() -> Vec<String> {
    vec!["Flat".into()]
}
fn default_methods() -> Vec<String> {
    vec!["hard_resize".into()]
}
fn default_recall() -> Vec<usize> {
    vec![1, 5, 10, 20]
}
fn default_threshold() -> f64 {
    25.0
}
fn default_weight() -> f32 {
    DEFAULT_MAJORITY_WEIGHT
}

/// The grid file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// Backbones.
    pub models: Vec<GridModel>,
    /// Datasets.
    pub datasets: Vec<GridDataset>,
    /// Aggregators (`gem`, `netvlad`, ...), DVGB defaults otherwise.
    #[serde(default = "default_aggregators")]
    pub aggregators: Vec<String>,
    /// Index specs (`Flat`, `IVF64,Flat`, `PQ16`, `HNSW32`, ...), trained on the database.
    #[serde(default = "default_specs")]
    pub index_specs: Vec<String>,
    /// PCA output dimensions; 0 = no PCA.
    #[serde(default = "default_pca")]
    pub pca_dims: Vec<usize>,
    /// Test-time methods.
    #[serde(default = "default_methods")]
    pub test_methods: Vec<String>,
    /// N values of Recall@N.
    #[serde(default = "default_recall")]
    pub recall: Vec<usize>,
    /// Positive radius in metres.
    #[serde(default = "default_threshold")]
    pub threshold_m: f64,
    /// Weight of majority voting.
    #[serde(default = "default_weight")]
    pub majority_weight: f32,
    /// Seed of NetVLAD's sampling and k-means.
    #[serde(default)]
    pub seed: u64,
}

/// One result row: the configuration, where it ran, and its figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    /// Unique configuration key (resume).
    pub key: String,
    /// Dataset name.
    pub dataset: String,
    /// Model name and its file's SHA-256.
    pub model: String,
    /// SHA-256 of the ONNX file.
    pub model_sha256: String,
    /// Database input size.
    pub input_size: [usize; 2],
    /// Aggregator description.
    pub aggregator: String,
    /// PCA dimension (0: none).
    pub pca_dim: usize,
    /// Index spec.
    #[serde(default)]
    pub index_spec: String,
    /// Test-time method.
    pub test_method: String,
    /// Majority-voting weight.
    pub majority_weight: f32,
    /// NetVLAD seed.
    pub seed: u64,
    /// Recall@N in percent.
    pub recall_at: BTreeMap<String, f64>,
    /// Queries and database images.
    pub num_queries: usize,
    /// Database images.
    pub num_database: usize,
    /// Descriptor dimension.
    pub descriptor_dim: usize,
    /// Localisation errors (m).
    pub top1_median_m: Option<f64>,
    /// 90th percentile of the top-1 error.
    pub top1_p90_m: Option<f64>,
    /// Median of the weighted estimate's error.
    pub weighted_median_m: Option<f64>,
    /// Backbone GFLOPs per database image and per query (with the test method).
    pub backbone_gflops: Option<f64>,
    /// Backbone GFLOPs per query.
    pub query_gflops: Option<f64>,
    /// Backbone parameters.
    pub params: Option<u64>,
    /// Model size (2^20 bytes).
    pub model_size_mb: Option<f64>,
    /// Database memory, measured and N×d×4.
    pub db_memory_bytes: usize,
    /// Table 4.4's estimate.
    pub db_memory_estimate_bytes: usize,
    /// Timings.
    pub extraction_ms_per_image: f64,
    /// Search (and merge) per query.
    pub matching_ms_per_query: f64,
    /// Describing the database images (and fitting NetVLAD / PCA), seconds.
    #[serde(default)]
    pub describe_db_s: f64,
    /// Training and filling the index from the descriptors, seconds.
    pub index_build_s: f64,
    /// `git describe --always --dirty` of the working tree.
    pub git_commit: String,
    /// Host, CPU and thread count.
    pub machine: String,
}

fn command_line(cmd: &str, args: &[&str]) -> Option<String> {
    let out = std::process::Command::new(cmd).args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Host, CPU model, cores and OS, for the rows.
fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let host = command_line("uname", &["-n"]).unwrap_or_else(|| "unknown".into());
    format!(
        "{host} · {cpu} · {threads} threads · {}",
        std::env::consts::OS
    )
}

fn rel(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

/// Runs `vgloc bench run`.
pub fn run(a: BenchRunArgs) -> Result<()> {
    let text = std::fs::read_to_string(&a.grid)
        .with_context(|| format!("reading {}", a.grid.display()))?;
    let grid: Grid =
        toml::from_str(&text).with_context(|| format!("parsing {}", a.grid.display()))?;
    let base = a.grid.parent().unwrap_or(Path::new("."));
    let methods: Vec<TestMethod> = grid
        .test_methods
        .iter()
        .map(|m| m.parse())
        .collect::<Result<_>>()?;
    let kinds: Vec<AggregatorKind> = grid
        .aggregators
        .iter()
        .map(|k| {
            k.parse::<AggregatorKind>()
                .map_err(|e| anyhow::anyhow!("aggregator {k:?}: {e}"))
        })
        .collect::<Result<_>>()?;
    ensure!(
        !grid.recall.is_empty() && !grid.recall.contains(&0),
        "recall values must be ≥ 1"
    );
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let log = a.out.join("results.jsonl");
    let mut rows: Vec<Row> = match std::fs::read_to_string(&log) {
        Ok(s) => s
            .lines()
            .filter(|l| !l.trim().is_empty())
            .map(serde_json::from_str)
            .collect::<Result<_, _>>()
            .with_context(|| format!("reading the resume log {}", log.display()))?,
        Err(_) => Vec::new(),
    };
    let done: HashSet<String> = rows.iter().map(|r| r.key.clone()).collect();
    let mut out = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log)?;
    let (git, host) = (
        command_line("git", &["describe", "--always", "--dirty"])
            .unwrap_or_else(|| "unknown".into()),
        machine(),
    );
    let specs: Vec<IndexSpec> = grid
        .index_specs
        .iter()
        .map(|s| s.parse())
        .collect::<Result<_>>()?;
    let per_build = specs.len() * methods.len();
    let total =
        grid.datasets.len() * grid.models.len() * kinds.len() * grid.pca_dims.len() * per_build;
    let mut i = 0;
    for ds in &grid.datasets {
        let root = rel(base, &ds.root);
        let lo = LoadOptions::default();
        let db_records = load_images(&root, Role::Database, &lo)?;
        let queries = load_images(&root, Role::Queries, &lo)?;
        for m in &grid.models {
            let path = rel(base, &m.path);
            let mut card = ModelCard::load_for(&path)?
                .with_context(|| format!("{} has no sidecar", path.display()))?;
            if let Some([h, w]) = m.resize {
                (card.preprocess.height, card.preprocess.width) = (h, w);
            }
            for &kind in &kinds {
                for &pca in &grid.pca_dims {
                    let spec = AggregatorSpec {
                        kind,
                        seed: grid.seed,
                        ..Default::default()
                    };
                    let key = |spec: &IndexSpec, method: TestMethod| {
                        format!(
                            "{}|{}|{}x{}|{}|pca{}|{spec}|{}|w{}|s{}",
                            ds.name,
                            card.name,
                            card.preprocess.height,
                            card.preprocess.width,
                            grid.aggregators[kinds.iter().position(|k| *k == kind).unwrap_or(0)],
                            pca,
                            method,
                            grid.majority_weight,
                            grid.seed
                        )
                    };
                    let all = || {
                        specs
                            .iter()
                            .flat_map(|s| methods.iter().map(move |&m| (s, m)))
                    };
                    if all().all(|(s, m)| done.contains(&key(s, m))) {
                        i += per_build;
                        eprintln!("[{i}/{total}] already done: {}", key(&specs[0], methods[0]));
                        continue;
                    }
                    let t0 = Instant::now();
                    let opts = BuildOptions {
                        aggregator: spec,
                        pca_dim: (pca > 0).then_some(pca),
                        metric: Metric::InnerProduct,
                        extract: ExtractOptions::default(),
                    };
                    let flat = build_database(&path, card.clone(), db_records.clone(), &opts)?;
                    let describe_s = t0.elapsed().as_secs_f64();
                    let pipeline = Pipeline::open(flat.meta.pipeline.clone(), None)?;
                    let mut current: Option<(IndexSpec, Database, f64)> = None;
                    for (spec, method) in all() {
                        i += 1;
                        let k = key(spec, method);
                        if done.contains(&k) {
                            continue;
                        }
                        // Specs come in order: one index per spec, shared by its methods.
                        if current.as_ref().is_none_or(|c| c.0 != *spec) {
                            let t1 = Instant::now();
                            let io = IndexOptions {
                                spec: *spec,
                                shards: 1,
                                seed: grid.seed,
                            };
                            let db = Database::new(flat.meta.clone(), flat.descriptors())?
                                .with_index(&io)?;
                            current = Some((*spec, db, t1.elapsed().as_secs_f64()));
                        }
                        let (_, db, build_s) = current.as_ref().expect("built above");
                        let build_s = *build_s;
                        let eo = EvalOptions {
                            threshold_m: grid.threshold_m,
                            recall_at: grid.recall.clone(),
                            extract: ExtractOptions::default(),
                        };
                        let tt = TestTimeOptions {
                            method,
                            majority_weight: grid.majority_weight,
                        };
                        let ev = evaluate_with_method(
                            db,
                            &pipeline,
                            &queries,
                            &eo,
                            &SearchParams::default(),
                            &tt,
                        )?;
                        let (r, mr) = (&ev.report, &ev.method);
                        let row = Row {
                            key: k.clone(),
                            dataset: ds.name.clone(),
                            model: card.name.clone(),
                            model_sha256: db.meta.pipeline.model.sha256.clone(),
                            input_size: mr.cost.input_size,
                            aggregator: r.aggregator.clone(),
                            pca_dim: pca,
                            index_spec: spec.to_string(),
                            test_method: method.to_string(),
                            majority_weight: grid.majority_weight,
                            seed: grid.seed,
                            recall_at: r.recall_at.clone(),
                            num_queries: r.num_queries,
                            num_database: r.num_database,
                            descriptor_dim: r.descriptor_dim,
                            top1_median_m: mr.localization.top1_median_m,
                            top1_p90_m: mr.localization.top1_p90_m,
                            weighted_median_m: mr.localization.weighted_median_m,
                            backbone_gflops: mr.cost.backbone_flops.map(|f| f as f64 / 1e9),
                            query_gflops: mr.cost.query_flops_per_image.map(|f| f / 1e9),
                            params: mr.cost.params,
                            model_size_mb: mr.cost.model_size_mb,
                            db_memory_bytes: r.db_memory_bytes,
                            db_memory_estimate_bytes: mr.cost.db_memory_estimate_bytes,
                            extraction_ms_per_image: r.extraction_ms_per_image,
                            matching_ms_per_query: r.matching_ms_per_query,
                            describe_db_s: describe_s,
                            index_build_s: build_s,
                            git_commit: git.clone(),
                            machine: host.clone(),
                        };
                        writeln!(out, "{}", serde_json::to_string(&row)?)?;
                        out.flush()?;
                        let first = grid
                            .recall
                            .iter()
                            .min()
                            .map(|n| n.to_string())
                            .unwrap_or_default();
                        eprintln!(
                            "[{i}/{total}] {k}: R@{first} {:.1}",
                            r.recall_at.get(&first).copied().unwrap_or(0.0)
                        );
                        rows.push(row);
                    }
                }
            }
        }
    }
    write_all(&a.out, &rows, &grid.recall)?;
    println!("{} rows → {}", rows.len(), a.out.display());
    Ok(())
}
