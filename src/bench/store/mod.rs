//! `vgloc bench store`: the same descriptors in the in-RAM index and in a Milvus collection
//! under the same spec, side by side in one run — import time, Recall@1/5 (geographic,
//! when positions are known) and recall of the exact top-k, and per-query latency p50/p99
//! and QPS of single-query searches sent one after another by 1, 2, ... clients at once
//! (each Milvus client on its own connection, as separate `vgloc serve` replicas are).

mod data;

use crate::dataset::positives_within;
use crate::index::{
    open_store, push_to, Database, DbMeta, DescriptorStore, IndexOptions, IndexSpec, Metric,
    PipelineBlob, SearchParams,
};
use anyhow::{ensure, Context, Result};
use clap::Args;
use data::{clustered, from_files, BenchData, ClusterShape};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

/// A store of each client (the in-RAM one is shared, as a server's threads share it).
type Opener<'a> = &'a (dyn Fn() -> Result<Arc<dyn DescriptorStore>> + Sync);

/// `vgloc bench store` arguments.
#[derive(Debug, Clone, Args)]
pub struct BenchStoreArgs {
    /// Database descriptors (.npy); with `X.csv` beside both files (`vgloc export`), the
    /// geographic Recall@N is measured too.
    #[arg(long, requires = "queries", required_unless_present = "clustered")]
    pub database: Option<PathBuf>,
    /// Query descriptors (.npy, same dimension).
    #[arg(long, requires = "database")]
    pub queries: Option<PathBuf>,
    /// Instead of files: N clustered unit vectors drawn in memory (one place per cluster).
    #[arg(long, value_name = "N", conflicts_with = "database")]
    pub clustered: Option<usize>,
    /// Dimension of the clustered set.
    #[arg(long, default_value_t = 256)]
    pub dim: usize,
    /// Queries of the clustered set.
    #[arg(long, default_value_t = 1000)]
    pub num_queries: usize,
    /// Clusters of the clustered set.
    #[arg(long, default_value_t = 2000)]
    pub clusters: usize,
    /// Noise per coordinate of the clustered set (the centres have scale 1).
    #[arg(long, default_value_t = 0.7)]
    pub noise: f32,
    /// Index spec(s) to compare (repeatable; default Flat and HNSW32). Milvus has Flat,
    /// IVF{n},Flat, IVF{n},PQ{m} and HNSW{M}.
    #[arg(long)]
    pub spec: Vec<String>,
    /// Milvus `HOST:PORT` (collections `vgloc_bench_*` are rewritten); without it only the
    /// in-RAM side runs.
    #[arg(long, value_name = "HOST:PORT")]
    pub milvus: Option<String>,
    /// Numbers of clients searching at once, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub clients: Vec<usize>,
    /// Neighbours per query.
    #[arg(long, default_value_t = 10)]
    pub k: usize,
    /// efSearch of HNSW (default: the server's).
    #[arg(long)]
    pub ef_search: Option<usize>,
    /// nprobe of IVF (default: the server's).
    #[arg(long)]
    pub nprobe: Option<usize>,
    /// Use only the first N queries.
    #[arg(long)]
    pub max_queries: Option<usize>,
    /// Geographic positive radius in metres.
    #[arg(long, default_value_t = 25.0)]
    pub threshold: f64,
    /// Seed of the clustered set and of HNSW levels.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write all rows as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
}

/// One backend under one spec with some clients.
#[derive(Debug, Clone, Serialize)]
pub struct StoreRow {
    /// `in RAM` or `Milvus`.
    pub backend: String,
    /// Index spec.
    pub spec: String,
    /// In RAM: building the index; Milvus: `vgloc push` (insert, flush, index, load), s.
    pub import_s: f64,
    /// Geographic Recall@1 / @5 (%), when positions are known.
    pub recall_at_1: Option<f64>,
    /// See `recall_at_1`.
    pub recall_at_5: Option<f64>,
    /// Mean share of the exact top-k found in the top-k.
    pub topk_recall: f64,
    /// Clients searching at once.
    pub clients: usize,
    /// Queries answered per second by all clients together.
    pub qps: f64,
    /// Median latency of one query, ms.
    pub p50_ms: f64,
    /// 99th percentile latency, ms.
    pub p99_ms: f64,
}

/// Runs `vgloc bench store`.
pub fn run(a: BenchStoreArgs) -> Result<()> {
    ensure!(a.k > 0, "--k must be positive");
    ensure!(
        !a.clients.is_empty() && a.clients.iter().all(|&c| c > 0),
        "--clients must be positive"
    );
    let data = load(&a)?;
    let specs: Vec<IndexSpec> = if a.spec.is_empty() {
        vec![IndexSpec::Flat, IndexSpec::Hnsw { m: 32 }]
    } else {
        a.spec.iter().map(|s| s.parse()).collect::<Result<_>>()?
    };
    let d = SearchParams::default();
    let params = SearchParams {
        nprobe: a.nprobe.unwrap_or(d.nprobe),
        ef_search: a.ef_search.unwrap_or(d.ef_search),
    };
    let (n, nq) = (data.records.len(), data.queries.len() / data.dim);
    eprintln!(
        "{}: {n} database and {nq} query vectors, k {}, nprobe {}, ef_search {}, {} cores, \
         load average {}",
        data.name,
        a.k,
        params.nprobe,
        params.ef_search,
        std::thread::available_parallelism().map_or(1, |c| c.get()),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .split(' ')
            .take(3)
            .collect::<Vec<_>>()
            .join(" ")
    );
    let truth = Truth::new(&data, a.k, a.threshold)?;
    let mut rows = Vec::new();
    for spec in specs {
        bench_spec(&a, &data, &truth, &params, spec, &mut rows)?;
    }
    print_rows(&rows);
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&rows)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}

/// The descriptors: `--database`/`--queries` files, else the clustered synthetic set.
fn load(a: &BenchStoreArgs) -> Result<BenchData> {
    Ok(match (&a.database, &a.queries, a.clustered) {
        (Some(d), Some(q), _) => from_files(d, q, a.max_queries)?,
        _ => clustered(ClusterShape {
            n: a.clustered
                .context("--database and --queries, or --clustered N")?,
            nq: a
                .max_queries
                .map_or(a.num_queries, |m| m.min(a.num_queries)),
            dim: a.dim,
            clusters: a.clusters,
            noise: a.noise,
            seed: a.seed,
        })?,
    })
}

/// Builds `spec` in RAM and measures it, then (`--milvus`) pushes it into a collection and
/// measures that; adds their rows.
fn bench_spec(
    a: &BenchStoreArgs,
    data: &BenchData,
    truth: &Truth,
    params: &SearchParams,
    spec: IndexSpec,
    rows: &mut Vec<StoreRow>,
) -> Result<()> {
    let t = Instant::now();
    let meta = DbMeta {
        vgloc_version: env!("CARGO_PKG_VERSION").into(),
        pipeline: PipelineBlob::from_json("null".into())?,
        metric: Metric::InnerProduct,
        dim: data.dim,
        records: data.records.clone(),
    };
    let opts = IndexOptions {
        spec,
        shards: 1,
        seed: a.seed,
    };
    let db = Arc::new(Database::build(meta, data.database.clone(), &opts)?);
    let import_s = t.elapsed().as_secs_f64();
    eprintln!("in RAM {spec}: built in {import_s:.1} s");
    measure(
        a,
        data,
        truth,
        params,
        rows,
        "in RAM",
        spec,
        import_s,
        &|| Ok(db.clone() as Arc<dyn DescriptorStore>),
    )?;
    if let Some(addr) = &a.milvus {
        let name = spec.to_string().replace(',', "_");
        let url = PathBuf::from(format!("milvus://{addr}/vgloc_bench_{name}"));
        let t = Instant::now();
        drop(push_to(&db, &url, Some(spec), true)?);
        let import_s = t.elapsed().as_secs_f64();
        eprintln!(
            "Milvus {spec}: pushed into {} in {import_s:.1} s",
            url.display()
        );
        measure(
            a,
            data,
            truth,
            params,
            rows,
            "Milvus",
            spec,
            import_s,
            &|| open_store(&url).map(Arc::from),
        )?;
    }
    Ok(())
}

/// The exact top-k and the geographic positives of every query.
struct Truth {
    topk: Vec<Vec<u64>>,
    positives: Option<Vec<Vec<usize>>>,
}

impl Truth {
    fn new(data: &BenchData, k: usize, threshold: f64) -> Result<Truth> {
        let topk = crate::index::search(
            &data.database,
            data.dim,
            &data.queries,
            k,
            Metric::InnerProduct,
        )?
        .into_iter()
        .map(|l| l.into_iter().map(|h| h.index as u64).collect())
        .collect();
        let positives = data.query_tags.as_ref().map(|tags| {
            let queries: Vec<_> = tags
                .iter()
                .map(|t| crate::dataset::ImageRecord {
                    path: PathBuf::new(),
                    tag: t.clone(),
                })
                .collect();
            positives_within(&data.records, &queries, threshold)
        });
        Ok(Truth { topk, positives })
    }
}

/// One client's latencies (ms) and the ids it got per query.
type ClientRun = (Vec<f64>, Vec<Vec<u64>>);

/// Times `clients` threads, each with a store of its own from `open`, sending every query
/// once, one at a time; the first client's answers give the recalls.
#[allow(clippy::too_many_arguments)]
fn measure(
    a: &BenchStoreArgs,
    data: &BenchData,
    truth: &Truth,
    params: &SearchParams,
    rows: &mut Vec<StoreRow>,
    backend: &str,
    spec: IndexSpec,
    import_s: f64,
    open: Opener,
) -> Result<()> {
    let dim = data.dim;
    let nq = data.queries.len() / dim;
    for &clients in &a.clients {
        let stores: Vec<Arc<dyn DescriptorStore>> =
            (0..clients).map(|_| open()).collect::<Result<_>>()?;
        // Warm-up: a few queries per client (connections, caches).
        for s in &stores {
            for q in data.queries.chunks(dim).take(5) {
                s.search(q, a.k, params, None)?;
            }
        }
        let t = Instant::now();
        let results: Vec<Result<ClientRun>> = std::thread::scope(|scope| {
            let handles: Vec<_> = stores
                .iter()
                .enumerate()
                .map(|(c, s)| {
                    scope.spawn(move || {
                        let (mut lat, mut ids) = (Vec::with_capacity(nq), vec![Vec::new(); nq]);
                        // Each client starts elsewhere in the query list.
                        for j in 0..nq {
                            let i = (j + c * nq / clients) % nq;
                            let t = Instant::now();
                            let hits =
                                s.search(&data.queries[i * dim..(i + 1) * dim], a.k, params, None)?;
                            lat.push(t.elapsed().as_secs_f64() * 1e3);
                            ids[i] = hits[0].iter().map(|h| h.id).collect();
                        }
                        Ok((lat, ids))
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err(anyhow::anyhow!("a client panicked")))
                })
                .collect()
        });
        let wall = t.elapsed().as_secs_f64();
        let mut lat = Vec::new();
        let mut first = None;
        for r in results {
            let (l, ids) = r?;
            lat.extend(l);
            first.get_or_insert(ids);
        }
        let ids = first.unwrap_or_default();
        lat.sort_by(f64::total_cmp);
        let pct = |p: f64| lat[((lat.len() as f64 * p).ceil() as usize).clamp(1, lat.len()) - 1];
        let row = StoreRow {
            backend: backend.to_string(),
            spec: spec.to_string(),
            import_s,
            recall_at_1: truth.positives.as_ref().map(|p| geo_recall(&ids, p, 1)),
            recall_at_5: truth.positives.as_ref().map(|p| geo_recall(&ids, p, 5)),
            topk_recall: topk_recall(&ids, &truth.topk),
            clients,
            qps: lat.len() as f64 / wall,
            p50_ms: pct(0.5),
            p99_ms: pct(0.99),
        };
        eprintln!("{}", line(&row));
        rows.push(row);
    }
    Ok(())
}

/// Percentage of queries with a positive among their first `n` answers.
fn geo_recall(ids: &[Vec<u64>], positives: &[Vec<usize>], n: usize) -> f64 {
    let hit = ids
        .iter()
        .zip(positives)
        .filter(|(l, p)| l.iter().take(n).any(|&i| p.contains(&(i as usize))))
        .count();
    100.0 * hit as f64 / ids.len().max(1) as f64
}

/// Mean share of the exact top-k found.
fn topk_recall(ids: &[Vec<u64>], truth: &[Vec<u64>]) -> f64 {
    let share = |(l, t): (&Vec<u64>, &Vec<u64>)| {
        t.iter().filter(|i| l.contains(i)).count() as f64 / t.len().max(1) as f64
    };
    ids.iter().zip(truth).map(share).sum::<f64>() / ids.len().max(1) as f64
}

fn opt(v: Option<f64>) -> String {
    v.map_or("–".into(), |x| format!("{x:.1}"))
}

fn line(r: &StoreRow) -> String {
    format!(
        "| {} | {} | {:.1} | {} | {} | {:.3} | {} | {:.1} | {:.2} | {:.2} |",
        r.spec,
        r.backend,
        r.import_s,
        opt(r.recall_at_1),
        opt(r.recall_at_5),
        r.topk_recall,
        r.clients,
        r.qps,
        r.p50_ms,
        r.p99_ms
    )
}

fn print_rows(rows: &[StoreRow]) {
    println!("| spec | backend | import s | R@1 | R@5 | top-k recall | clients | QPS | p50 ms | p99 ms |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        println!("{}", line(r));
    }
}
