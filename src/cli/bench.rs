//! `vgloc bench index`: QPS, recall, build time and memory of index specs on `.npy`
//! descriptors, optionally with FAISS (`faiss-cpu` in a Python venv) on the same data,
//! threads, batches and timing loop, in the same run.

// Declared here so that registering the subcommand stays within this file.

use super::bench_report::{membw, print_table, Report, Row};
use crate::index::{npy, Index, IndexOptions, IndexSpec, Metric, SearchParams};
use anyhow::{bail, ensure, Context, Result};
use clap::{Args, Subcommand};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// The FAISS side, run by `--compare-faiss`.
const FAISS_SCRIPT: &str = include_str!("../../bench/faiss_bench.py");

/// `vgloc bench` subcommands.
#[derive(Debug, Subcommand)]
#[allow(clippy::large_enum_variant)] // parsed once per process: boxing would buy nothing
pub enum BenchCommand {
    /// Index types on .npy descriptors: QPS, recall of the exact top-k, build time, memory.
    Index(BenchIndexArgs),
    /// Backbone speed: ms/batch, ms/image, images/s of an ONNX model (optionally vs onnxruntime).
    Extract(super::bench_extract::BenchExtractArgs),
    /// A grid (TOML) of models × aggregators × PCA × test methods × datasets → JSON, CSV, Markdown.
    Run(super::bench_run::BenchRunArgs),
    /// The same descriptors in RAM and in Milvus, same spec: import, recall, QPS, p50/p99.
    Store(super::bench_store::BenchStoreArgs),
    /// The training engine: seconds per optimiser step and per described map on a model's cut.
    Train(super::bench_train::BenchTrainArgs),
}

/// `vgloc bench index` arguments (worker threads: the global `--threads`).
#[derive(Debug, Clone, Args)]
pub struct BenchIndexArgs {
    /// Database descriptors (`rows × dim` float32 .npy); a sibling `.csv` written by
    /// `vgloc export` adds geographic Recall@N.
    #[arg(long)]
    pub database: PathBuf,
    /// Query descriptors (.npy, same dimension).
    #[arg(long)]
    pub queries: PathBuf,
    /// Index spec(s) to measure (repeatable); none: a sweep sized to the data.
    #[arg(long)]
    pub spec: Vec<String>,
    /// nprobe value(s), comma-separated (IVF/IMI specs).
    #[arg(long, value_delimiter = ',')]
    pub nprobe: Vec<usize>,
    /// efSearch value(s), comma-separated (HNSW specs).
    #[arg(long, value_delimiter = ',')]
    pub ef_search: Vec<usize>,
    /// Neighbours per query.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// Similarity.
    #[arg(long, default_value = "ip", value_parser = ["ip", "l2"])]
    pub metric: String,
    /// Shards of our indexes (FAISS runs unsharded).
    #[arg(long, default_value_t = 1)]
    pub shards: usize,
    /// Queries per search call.
    #[arg(long, default_value_t = 100)]
    pub batch: usize,
    /// Repeat the query set until at least this many seconds were timed.
    #[arg(long, default_value_t = 1.0)]
    pub min_time: f64,
    /// Time each engine this many times (each at least `--min-time`) after its warm-up
    /// batch and keep the best, for vgloc and FAISS alike (issue 23's protocol: 3).
    #[arg(long, default_value_t = 3)]
    pub best_of: usize,
    /// Use only the first N queries.
    #[arg(long)]
    pub max_queries: Option<usize>,
    /// Geographic positive radius in metres.
    #[arg(long, default_value_t = 25.0)]
    pub threshold: f64,
    /// Seed of training and HNSW levels.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also run every spec through faiss-cpu and print the ratios.
    #[arg(long)]
    pub compare_faiss: bool,
    /// Python with faiss-cpu and numpy (default: .venv-bench/bin/python if present, else python3).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Size of the buffer of the memory-bandwidth probe, MiB (0: skip the probe).
    #[arg(long, default_value_t = 512)]
    pub membw_mib: usize,
    /// Write all rows as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
}

/// Runs a `vgloc bench` command.
pub fn run(c: BenchCommand) -> Result<()> {
    match c {
        BenchCommand::Index(a) => run_index(a).map(|_| ()),
        BenchCommand::Run(a) => super::bench_run::run(a),
        BenchCommand::Extract(a) => super::bench_extract::run(a).map(|_| ()),
        BenchCommand::Store(a) => super::bench_store::run(a),
        BenchCommand::Train(a) => super::bench_train::run(a),
    }
}

/// One spec and the knob values to time it with.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Job {
    /// Factory string.
    pub spec: String,
    /// Search parameters, one timed run each.
    pub knobs: Vec<SearchParams>,
}

fn knobs(spec: IndexSpec, nprobe: &[usize], ef: &[usize]) -> Vec<SearchParams> {
    let d = SearchParams::default();
    match spec {
        IndexSpec::IvfFlat { .. } | IndexSpec::IvfPq { .. } | IndexSpec::ImiPq { .. } => {
            let v = if nprobe.is_empty() {
                vec![d.nprobe]
            } else {
                nprobe.to_vec()
            };
            v.into_iter()
                .map(|nprobe| SearchParams { nprobe, ..d })
                .collect()
        }
        IndexSpec::Hnsw { .. } => {
            let v = if ef.is_empty() {
                vec![d.ef_search]
            } else {
                ef.to_vec()
            };
            v.into_iter()
                .map(|ef_search| SearchParams { ef_search, ..d })
                .collect()
        }
        _ => vec![d],
    }
}

/// The default sweep for `n` vectors of dimension `dim`: Flat, IVF-Flat, PQ, IVF-PQ, IMI-PQ
/// and HNSW32, each over a range of its knob.
pub fn sweep(n: usize, dim: usize) -> Vec<Job> {
    let nlist =
        ((4.0 * (n as f64).sqrt()).log2().round().exp2() as usize).clamp(16, (n / 39).max(16));
    let target = (dim / 8).clamp(8, 64);
    let m = (2..=target)
        .rev()
        .find(|&m| dim.is_multiple_of(m) && m.is_multiple_of(2))
        .unwrap_or(1);
    let bits = (((n as f64 / 16.0).log(4.0)).round() as u32).clamp(3, 10);
    let mut jobs = vec![
        "Flat".to_string(),
        format!("IVF{nlist},Flat"),
        format!("PQ{m}"),
        format!("IVF{nlist},PQ{m}"),
        format!("IMI2x{bits},PQ{m}"),
        "HNSW32".to_string(),
    ];
    if n < 256 {
        jobs.truncate(2);
    }
    jobs.into_iter()
        .filter_map(|s| {
            let spec: IndexSpec = s.parse().ok()?;
            spec.validate(dim, n).ok()?;
            let np: Vec<usize> = match spec {
                IndexSpec::ImiPq { .. } => vec![16, 64, 256, 1024],
                _ => vec![1, 4, 16, 64],
            };
            Some(Job {
                spec: s,
                knobs: knobs(spec, &np, &[16, 32, 64, 128]),
            })
        })
        .collect()
}

/// Runs `vgloc bench index` and returns the report.
pub fn run_index(a: BenchIndexArgs) -> Result<Report> {
    ensure!(a.k > 0 && a.batch > 0, "--k and --batch must be positive");
    let metric: Metric = a.metric.parse()?;
    let db = npy::read_f32(&a.database)?;
    let mut q = npy::read_f32(&a.queries)?;
    ensure!(
        db.cols == q.cols,
        "database dimension {} ≠ query dimension {}",
        db.cols,
        q.cols
    );
    if let Some(m) = a.max_queries {
        q.rows = q.rows.min(m);
        q.data.truncate(q.rows * q.cols);
    }
    let (n, nq, dim) = (db.rows, q.rows, db.cols);
    let threads = rayon::current_num_threads();
    let jobs: Vec<Job> = if a.spec.is_empty() {
        sweep(n, dim)
    } else {
        a.spec
            .iter()
            .map(|s| {
                Ok(Job {
                    spec: s.clone(),
                    knobs: knobs(s.parse()?, &a.nprobe, &a.ef_search),
                })
            })
            .collect::<Result<_>>()?
    };
    eprintln!(
        "{n} database and {nq} query vectors of dimension {dim}, {threads} threads, batch {}",
        a.batch
    );
    let gt: Vec<Vec<usize>> = crate::index::search(&db.data, dim, &q.data, a.k, metric)?
        .into_iter()
        .map(|l| l.into_iter().map(|h| h.index).collect())
        .collect();
    let positives = geo_positives(&a.database, &a.queries, nq, a.threshold)?;
    let mut report = Report::new(
        n,
        nq,
        dim,
        &a.metric,
        a.k,
        a.batch,
        threads,
        membw(a.membw_mib),
    );
    for job in &jobs {
        let spec: IndexSpec = job.spec.parse()?;
        let t = Instant::now();
        let opts = IndexOptions {
            spec,
            shards: a.shards,
            seed: a.seed,
        };
        let index = Index::build(dim, metric, db.data.clone(), &opts)?;
        let build_s = t.elapsed().as_secs_f64();
        for p in &job.knobs {
            let timing = (a.min_time, a.best_of);
            let (ids, secs) = time_search(&q.data, dim, a.batch, timing, |b| {
                Ok(index
                    .search(b, a.k, p)?
                    .into_iter()
                    .map(|l| l.into_iter().map(|h| h.index as i64).collect())
                    .collect())
            })?;
            let row = Row::new(
                "vgloc",
                &job.spec,
                a.shards,
                p,
                build_s,
                index.memory_bytes(),
                nq,
                secs,
                &ids,
                &gt,
                positives.as_deref(),
                a.k,
            );
            eprintln!("{}", row.line());
            report.rows.push(row);
        }
    }
    if a.compare_faiss {
        faiss(&a, &jobs, threads, &gt, positives.as_deref(), &mut report)?;
    }
    report.finish();
    print_table(&report)?;
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(report)
}

/// Runs `search` over the queries in batches: one batch of warm-up, then `best_of`
/// timings (`timing = (min_time, best_of)`), each of whole passes until `min_time` is
/// reached. Returns the first pass's ids and the best timing's seconds per pass.
pub fn time_search(
    q: &[f32],
    dim: usize,
    batch: usize,
    (min_time, best_of): (f64, usize),
    mut search: impl FnMut(&[f32]) -> Result<Vec<Vec<i64>>>,
) -> Result<(Vec<Vec<i64>>, f64)> {
    search(&q[..q.len().min(batch * dim)])?;
    let (mut ids, mut best) = (Vec::new(), f64::INFINITY);
    for round in 0..best_of.max(1) {
        let (mut passes, t) = (0u32, Instant::now());
        loop {
            for b in q.chunks(batch * dim) {
                let r = search(b)?;
                if round == 0 && passes == 0 {
                    ids.extend(r);
                }
            }
            passes += 1;
            if t.elapsed().as_secs_f64() >= min_time || passes >= 50 {
                break;
            }
        }
        best = best.min(t.elapsed().as_secs_f64() / passes as f64);
    }
    Ok((ids, best))
}

/// Geographic positives of each query, when `X.csv` files sit next to both `.npy` files.
fn geo_positives(
    db: &Path,
    q: &Path,
    nq: usize,
    threshold: f64,
) -> Result<Option<Vec<Vec<usize>>>> {
    let (dc, qc) = (db.with_extension("csv"), q.with_extension("csv"));
    if !(dc.is_file() && qc.is_file()) {
        return Ok(None);
    }
    let (dp, qp) = (
        super::db::read_positions(&dc)?,
        super::db::read_positions(&qc)?,
    );
    Ok(Some(
        qp.iter()
            .take(nq)
            .map(|&(e, n)| {
                (0..dp.len())
                    .filter(|&i| (dp[i].0 - e).hypot(dp[i].1 - n) <= threshold)
                    .collect()
            })
            .collect(),
    ))
}

fn faiss(
    a: &BenchIndexArgs,
    jobs: &[Job],
    threads: usize,
    gt: &[Vec<usize>],
    pos: Option<&[Vec<usize>]>,
    report: &mut Report,
) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("vgloc-bench-faiss-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let script = dir.join("faiss_bench.py");
    std::fs::write(&script, FAISS_SCRIPT)?;
    std::fs::write(dir.join("jobs.json"), serde_json::to_string(jobs)?)?;
    let python = a.python.clone().unwrap_or_else(|| {
        let venv = PathBuf::from(".venv-bench/bin/python");
        if venv.exists() {
            venv
        } else {
            PathBuf::from("python3")
        }
    });
    let mut cmd = std::process::Command::new(&python);
    cmd.arg(&script)
        .arg("--database")
        .arg(&a.database)
        .arg("--queries")
        .arg(&a.queries)
        .arg("--out")
        .arg(&dir);
    for (k, v) in [
        ("--threads", threads.to_string()),
        ("--k", a.k.to_string()),
        ("--batch", a.batch.to_string()),
        ("--min-time", a.min_time.to_string()),
        ("--best-of", a.best_of.to_string()),
        ("--metric", a.metric.clone()),
        (
            "--max-queries",
            a.max_queries.unwrap_or(usize::MAX).to_string(),
        ),
    ] {
        cmd.arg(k).arg(v);
    }
    eprintln!(
        "running FAISS with {} ({threads} threads)",
        python.display()
    );
    let status = cmd
        .status()
        .with_context(|| format!("running {}", python.display()))?;
    if !status.success() {
        bail!("the FAISS benchmark failed ({status}); is faiss-cpu installed for {}? (python -m venv .venv-bench && .venv-bench/bin/pip install faiss-cpu numpy)", python.display());
    }
    let out: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results.json"))?)?;
    report.faiss_version = out["faiss_version"].as_str().map(String::from);
    let nq = gt.len();
    for job in out["jobs"]
        .as_array()
        .context("FAISS results have no jobs")?
    {
        let spec = job["spec"].as_str().unwrap_or_default();
        if let Some(e) = job["error"].as_str() {
            eprintln!("FAISS could not build {spec}: {e}");
            continue;
        }
        if job["metric"].as_str().is_some_and(|m| m != a.metric) {
            eprintln!(
                "note: FAISS ran {spec} with metric {} (it has no {} version)",
                job["metric"], a.metric
            );
        }
        for run in job["runs"].as_array().context("FAISS job has no runs")? {
            let ids = npy::read_i64(&dir.join(run["ids"].as_str().unwrap_or_default()))?;
            let rows: Vec<Vec<i64>> = ids
                .data
                .chunks(ids.cols.max(1))
                .map(|r| r.to_vec())
                .collect();
            let p = SearchParams {
                nprobe: run["nprobe"].as_u64().unwrap_or(0) as usize,
                ef_search: run["ef_search"].as_u64().unwrap_or(0) as usize,
            };
            let secs = run["seconds"].as_f64().unwrap_or(f64::NAN);
            let mem = job["memory_bytes"].as_u64().unwrap_or(0) as usize;
            let row = Row::new(
                "faiss",
                spec,
                1,
                &p,
                job["build_s"].as_f64().unwrap_or(f64::NAN),
                mem,
                nq,
                secs,
                &rows,
                gt,
                pos,
                a.k,
            );
            eprintln!("{}", row.line());
            report.rows.push(row);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}
