//! `vgloc bench index`: QPS, recall, build time and memory of index specs on `.npy`
//! descriptors, optionally with FAISS (`faiss-cpu` in a Python venv) on the same data,
//! threads, batches and timing loop, in the same run.

// Declared here so that registering the subcommand stays within this file.

use super::bench_faiss::{faiss, geo_positives};
use super::bench_report::{membw, print_table, Report, Row};
use super::bench_stream::{peak_rss_bytes, reset_peak_rss, Source};
use crate::index::{npy, IndexOptions, IndexSpec, Metric, SearchParams};
use anyhow::{ensure, Context, Result};
use clap::{Args, Subcommand};
use std::path::PathBuf;
use std::time::Instant;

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
    /// Read the database this many rows at a time instead of loading it (both engines):
    /// the index is then the only copy held, trained on the rows it would sample anyway.
    #[arg(long, value_name = "ROWS")]
    pub stream_rows: Option<usize>,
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
    let db = Source::open(&a.database, a.stream_rows)?;
    let mut q = npy::read_f32(&a.queries)?;
    let (n, dim) = db.shape();
    ensure!(
        dim == q.cols,
        "database dimension {dim} ≠ query dimension {}",
        q.cols
    );
    if let Some(m) = a.max_queries {
        q.rows = q.rows.min(m);
        q.data.truncate(q.rows * q.cols);
    }
    let nq = q.rows;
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
    let gt = db.exact(&q.data, a.k, metric)?;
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
    // Spec by spec, vgloc then FAISS (one process after the other, never both holding
    // an index), so that both see the same load on a shared machine.
    for job in &jobs {
        let opts = IndexOptions {
            spec: job.spec.parse()?,
            shards: a.shards,
            seed: a.seed,
        };
        reset_peak_rss();
        let (index, build_s) = db.build(metric, &opts)?;
        for p in &job.knobs {
            let timing = (a.min_time, a.best_of);
            let (ids, secs) = time_search(&q.data, dim, a.batch, timing, |b| {
                Ok(index
                    .search(b, a.k, p)?
                    .into_iter()
                    .map(|l| l.into_iter().map(|h| h.index as i64).collect())
                    .collect())
            })?;
            let mut row = Row::new(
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
            row.peak_rss_bytes = peak_rss_bytes();
            eprintln!("{}", row.line());
            report.rows.push(row);
        }
        drop(index);
        if a.compare_faiss {
            let one = std::slice::from_ref(job);
            faiss(&a, one, threads, &gt, positives.as_deref(), &mut report)?;
        }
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
