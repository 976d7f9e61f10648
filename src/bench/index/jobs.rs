//! What `vgloc bench index` times: its arguments, and the jobs (a spec and its knob values)
//! they expand to, which the FAISS side runs too.

use crate::index::{IndexSpec, Metric, SearchParams};
use clap::Args;
use std::path::PathBuf;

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
    #[arg(long, value_enum, default_value_t = Metric::InnerProduct)]
    pub metric: Metric,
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

/// One spec and the knob values to time it with.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Job {
    /// Factory string.
    pub spec: String,
    /// Search parameters, one timed run each.
    pub knobs: Vec<SearchParams>,
}

pub(super) fn knobs(spec: IndexSpec, nprobe: &[usize], ef: &[usize]) -> Vec<SearchParams> {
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
