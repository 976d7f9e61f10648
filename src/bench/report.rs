//! Rows, tables and the memory-bandwidth probe of `vgloc bench index`.

use crate::index::{IndexSpec, SearchParams};
use rayon::prelude::*;
use serde::Serialize;
use std::time::Instant;

/// Memory bandwidth of this machine with the benchmark's threads.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Membw {
    /// Bytes read per second by a parallel sum over a buffer (512 MiB by default), in GB/s.
    pub read_gbps: f64,
    /// Bytes copied per second by a parallel `memcpy` of half of it (each byte is read and
    /// written, so the traffic is twice this), in GB/s.
    pub copy_gbps: f64,
}

/// Measures [`Membw`] over `mib` MiB (best of 5 passes each); zeros when `mib` is 0.
pub fn membw(mib: usize) -> Membw {
    if mib == 0 {
        return Membw {
            read_gbps: 0.0,
            copy_gbps: 0.0,
        };
    }
    let src: Vec<u64> = (0..(mib as u64) << 17).collect();
    let best = |f: &mut dyn FnMut()| {
        (0..5)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .fold(f64::INFINITY, f64::min)
    };
    let read = best(&mut || {
        let s: u64 = src
            .par_chunks(1 << 16)
            .map(|c| c.iter().fold(0u64, |a, &b| a.wrapping_add(b)))
            .sum();
        std::hint::black_box(s);
    });
    let half = &src[..src.len() / 2];
    let mut dst = vec![0u64; half.len()];
    let copy = best(&mut || {
        dst.par_chunks_mut(1 << 16)
            .zip(half.par_chunks(1 << 16))
            .for_each(|(a, b)| a.copy_from_slice(b));
        std::hint::black_box(&dst[0]);
    });
    Membw {
        read_gbps: (src.len() * 8) as f64 / read / 1e9,
        copy_gbps: (half.len() * 8) as f64 / copy / 1e9,
    }
}

/// One timed (engine, spec, knob) combination.
#[derive(Debug, Clone, Serialize)]
pub struct Row {
    /// `vgloc` or `faiss`.
    pub engine: String,
    /// Factory string.
    pub spec: String,
    /// Shards.
    pub shards: usize,
    /// nprobe (IVF/IMI only).
    pub nprobe: Option<usize>,
    /// efSearch (HNSW only).
    pub ef_search: Option<usize>,
    /// Training plus adding all vectors, seconds.
    pub build_s: f64,
    /// Bytes held by the index.
    pub memory_bytes: usize,
    /// Queries per second.
    pub qps: f64,
    /// Milliseconds per query (1000 / qps).
    pub ms_per_query: f64,
    /// Mean share of the exact top-k found in the top-k.
    pub recall_at_k: f64,
    /// Share of queries whose exact nearest neighbour is ranked first.
    pub nn_recall_at_1: f64,
    /// Share of queries whose exact nearest neighbour is in the first 5.
    pub nn_recall_at_5: f64,
    /// Geographic Recall@1 (%), when positions are known.
    pub geo_recall_at_1: Option<f64>,
    /// Geographic Recall@5 (%), when positions are known.
    pub geo_recall_at_5: Option<f64>,
    /// Peak resident set size of the engine's process from the start of this spec's build
    /// to the end of this search (Linux only), bytes: the index plus whatever else it held.
    pub peak_rss_bytes: Option<usize>,
    /// Flat only: database bytes streamed per second (database size × search calls / time), GB/s.
    pub scan_gbps: Option<f64>,
}

impl Row {
    /// Scores `ids` (per query) against the exact top-k and the geographic positives.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        engine: &str,
        spec: &str,
        shards: usize,
        p: &SearchParams,
        build_s: f64,
        memory_bytes: usize,
        nq: usize,
        secs: f64,
        ids: &[Vec<i64>],
        gt: &[Vec<usize>],
        pos: Option<&[Vec<usize>]>,
        k: usize,
    ) -> Row {
        let parsed: Option<IndexSpec> = spec.parse().ok();
        let share = |f: &dyn Fn(&[i64], &[usize]) -> f64| {
            ids.iter().zip(gt).map(|(a, b)| f(a, b)).sum::<f64>() / nq.max(1) as f64
        };
        let nn_at = |n: usize| {
            share(&|a, b| {
                f64::from(
                    b.first()
                        .is_some_and(|&t| a.iter().take(n).any(|&x| x == t as i64)),
                )
            })
        };
        let geo = |n: usize| {
            pos.map(|pos| {
                100.0
                    * ids
                        .iter()
                        .zip(pos)
                        .filter(|(a, p)| {
                            a.iter()
                                .take(n)
                                .any(|&x| x >= 0 && p.binary_search(&(x as usize)).is_ok())
                        })
                        .count() as f64
                    / nq.max(1) as f64
            })
        };
        Row {
            engine: engine.into(),
            spec: spec.into(),
            shards,
            nprobe: parsed.and_then(|s| s.nlist()).map(|_| p.nprobe),
            ef_search: matches!(parsed, Some(IndexSpec::Hnsw { .. })).then_some(p.ef_search),
            build_s,
            memory_bytes,
            qps: nq as f64 / secs,
            ms_per_query: secs * 1e3 / nq.max(1) as f64,
            recall_at_k: share(&|a, b| {
                a.iter()
                    .take(k)
                    .filter(|&&x| b.iter().any(|&t| t as i64 == x))
                    .count() as f64
                    / k as f64
            }),
            nn_recall_at_1: nn_at(1),
            nn_recall_at_5: nn_at(5),
            geo_recall_at_1: geo(1),
            geo_recall_at_5: geo(5),
            peak_rss_bytes: None,
            scan_gbps: None,
        }
    }

    /// The knob as text (`nprobe=16`, `ef=64` or `-`).
    pub fn knob(&self) -> String {
        match (self.nprobe, self.ef_search) {
            (Some(n), _) => format!("nprobe={n}"),
            (_, Some(e)) => format!("ef={e}"),
            _ => "-".into(),
        }
    }

    /// A one-line summary for progress output.
    pub fn line(&self) -> String {
        format!(
            "{:<6} {:<18} {:<12} build {:>7.2} s  {:>9.2} MB  {:>9.0} QPS  R@k {:.3}  1-R@1 {:.3}",
            self.engine,
            self.spec,
            self.knob(),
            self.build_s,
            self.memory_bytes as f64 / 1e6,
            self.qps,
            self.recall_at_k,
            self.nn_recall_at_1
        )
    }
}

/// Everything `bench index` measured.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    /// Database vectors.
    pub n: usize,
    /// Queries.
    pub nq: usize,
    /// Dimension.
    pub dim: usize,
    /// `ip` or `l2`.
    pub metric: String,
    /// Neighbours per query.
    pub k: usize,
    /// Queries per search call.
    pub batch: usize,
    /// Worker threads (ours and FAISS's).
    pub threads: usize,
    /// Memory bandwidth.
    pub membw: Membw,
    /// faiss.__version__, when compared.
    pub faiss_version: Option<String>,
    /// All rows.
    pub rows: Vec<Row>,
}

impl Report {
    /// An empty report.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        n: usize,
        nq: usize,
        dim: usize,
        metric: &str,
        k: usize,
        batch: usize,
        threads: usize,
        membw: Membw,
    ) -> Self {
        Report {
            n,
            nq,
            dim,
            metric: metric.into(),
            k,
            batch,
            threads,
            membw,
            faiss_version: None,
            rows: Vec::new(),
        }
    }

    /// Fills `scan_gbps` of the Flat rows: database bytes × search calls / time.
    pub fn finish(&mut self) {
        // Measured spec by spec, both engines in turn; listed engine by engine.
        self.rows.sort_by_key(|r| r.engine != "vgloc");
        let db_bytes = (self.n * self.dim * 4) as f64;
        let calls = self.nq.div_ceil(self.batch) as f64;
        for row in self.rows.iter_mut().filter(|r| r.spec == "Flat") {
            row.scan_gbps = Some(db_bytes * calls * row.qps / self.nq as f64 / 1e9);
        }
    }
}

/// Prints all rows, then ours-vs-FAISS ratios for the combinations both ran.
pub fn print_table(r: &Report) -> std::io::Result<()> {
    outln!(
        "{} × {} database, {} queries, k={}, batch {}, {} threads; memory read {:.1} GB/s, memcpy {:.1} GB/s",
        r.n, r.dim, r.nq, r.k, r.batch, r.threads, r.membw.read_gbps, r.membw.copy_gbps
    )?;
    outln!(
        "{:<6} {:<18} {:<12} {:>9} {:>10} {:>9} {:>10} {:>9} {:>7} {:>7} {:>7} {:>7}",
        "engine",
        "spec",
        "knob",
        "build s",
        "MB",
        "peak MB",
        "QPS",
        "ms/query",
        "R@k",
        "1-R@1",
        "geoR@1",
        "geoR@5"
    )?;
    for row in &r.rows {
        let geo = |v: Option<f64>| v.map_or("-".into(), |x| format!("{x:.1}"));
        outln!(
            "{:<6} {:<18} {:<12} {:>9.2} {:>10.2} {:>9} {:>10.0} {:>9.3} {:>7.3} {:>7.3} {:>7} {:>7}",
            row.engine,
            row.spec,
            row.knob(),
            row.build_s,
            row.memory_bytes as f64 / 1e6,
            row.peak_rss_bytes
                .map_or("-".into(), |b| format!("{:.0}", b as f64 / 1e6)),
            row.qps,
            row.ms_per_query,
            row.recall_at_k,
            row.nn_recall_at_1,
            geo(row.geo_recall_at_1),
            geo(row.geo_recall_at_5)
        )?;
        if let Some(gbps) = row.scan_gbps {
            outln!(
                "{:<6} {:<18} scans {gbps:.1} GB/s = {:.0}% of the measured read bandwidth",
                "",
                "",
                100.0 * gbps / r.membw.read_gbps
            )?;
        }
    }
    let faiss: Vec<&Row> = r.rows.iter().filter(|x| x.engine == "faiss").collect();
    if faiss.is_empty() {
        return Ok(());
    }
    outln!(
        "\nvgloc / FAISS: {:<18} {:<12} {:>8} {:>10} {:>9} {:>9}",
        "spec",
        "knob",
        "QPS ×",
        "build ×",
        "memory ×",
        "Δ1-R@1"
    )?;
    for ours in r.rows.iter().filter(|x| x.engine == "vgloc") {
        if let Some(f) = faiss
            .iter()
            .find(|f| f.spec == ours.spec && f.knob() == ours.knob())
        {
            outln!(
                "{:<14} {:<18} {:<12} {:>8.2} {:>10.2} {:>9.2} {:>+9.3}",
                "",
                ours.spec,
                ours.knob(),
                ours.qps / f.qps,
                f.build_s / ours.build_s,
                ours.memory_bytes as f64 / f.memory_bytes.max(1) as f64,
                ours.nn_recall_at_1 - f.nn_recall_at_1
            )?;
        }
    }
    outln!("(QPS × and build ×: > 1 means vgloc is faster; memory ×: < 1 means vgloc is smaller)")
}
