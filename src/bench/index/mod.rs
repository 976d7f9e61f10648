//! `vgloc bench index`: QPS, recall, build time and memory of index specs on `.npy`
//! descriptors, optionally with FAISS (`faiss-cpu` in a Python venv) on the same data,
//! threads, batches and timing loop, in the same run.

mod faiss;
mod jobs;

use crate::bench::report::{membw, print_table, Report, Row};
use crate::bench::stream::{peak_rss_bytes, reset_peak_rss, Source};
use crate::index::{npy, IndexOptions};
use anyhow::{ensure, Context, Result};
use faiss::{faiss, geo_positives};
use jobs::knobs;
pub use jobs::{sweep, BenchIndexArgs, Job};
use std::time::Instant;

/// Runs `vgloc bench index` and returns the report.
pub fn run_index(a: BenchIndexArgs) -> Result<Report> {
    ensure!(a.k > 0 && a.batch > 0, "--k and --batch must be positive");
    let metric = a.metric;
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
        metric.as_str(),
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
