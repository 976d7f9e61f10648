//! Searching an [`Index`]: the exact scan for Flat, and (query, shard) jobs in parallel for
//! the others — ADC scans of PQ codes, inverted-list scans after probing the coarse
//! quantizer (with FAISS's precomputed L2 tables for residual PQ), HNSW graph searches.

use super::ann::{Index, List, Shard};
use super::coarse::Coarse;
use super::exact::scan as exact_scan;
use super::hnsw::Space;
use super::pq::{self, KSUB};
use super::simd::{dot, dot4, l2sq, l2sq4};
use super::topk::{merge, to_neighbors, TopK};
use super::{IndexSpec, Metric, Neighbor, SearchParams};
use anyhow::{ensure, Result};
use rayon::prelude::*;

/// Queries whose PQ tables are built together (bounds their memory to 256 × m × 1 KiB).
const QUERY_CHUNK: usize = 256;

/// What one (query, shard) job reads.
struct Job<'a> {
    /// The query.
    q: &'a [f32],
    /// Its probed lists with their coarse distances (IVF / IMI).
    probes: &'a [(f32, u32)],
    /// Its shared PQ table (`m × 256`), or empty.
    table: &'a [f32],
}

/// Largest precomputed IVFPQ L2 table (FAISS's `precomputed_table_max_bytes`).
const MAX_TERM2_BYTES: usize = 1 << 31;

/// (IMI), as FAISS's `use_precomputed_table`; derived from the trained parts, not stored.
#[derive(Debug, Clone, Default)]
pub(crate) enum Term2 {
    #[default]
    None,
    Ivf(Vec<f32>),
    Imi([Vec<f32>; 2]),
}

impl Index {
    pub(crate) fn make_term2(&self) -> Term2 {
        let (Some(c), Some(pq), Metric::L2) = (&self.coarse, &self.pq, self.metric) else {
            return Term2::None;
        };
        // 2⟨c_q, p_qj⟩ + ‖p_qj‖² for every centroid row `c` of dimension `pq.dim` (or a half).
        let table = |cents: &[f32], width: usize, sub0: usize, nsub: usize| -> Vec<f32> {
            let rows = cents.len() / width;
            let mut out = vec![0f32; rows * nsub * KSUB];
            out.par_chunks_mut(nsub * KSUB)
                .zip(cents.par_chunks(width))
                .for_each(|(o, c)| {
                    for (s, os) in o.chunks_exact_mut(KSUB).enumerate() {
                        let q = sub0 + s;
                        let cs = &c[s * pq.dsub..(s + 1) * pq.dsub];
                        for (j, v) in os.iter_mut().enumerate() {
                            let p = &pq.centroids[(q * KSUB + j) * pq.dsub..][..pq.dsub];
                            *v = 2.0 * dot(cs, p) + pq.norms()[q * KSUB + j];
                        }
                    }
                });
            out
        };
        match c {
            Coarse::Ivf { centroids, .. } => {
                if c.nlist() * pq.m * KSUB * 4 > MAX_TERM2_BYTES {
                    return Term2::None;
                }
                Term2::Ivf(table(centroids, self.dim, 0, pq.m))
            }
            Coarse::Imi { halves, .. } => {
                let (h, mh) = (self.dim / 2, pq.m / 2);
                Term2::Imi([table(&halves[0], h, 0, mh), table(&halves[1], h, mh, mh)])
            }
        }
    }
    /// The `k` nearest indexed vectors of each query (`nq × dim`), best first.
    pub fn search(
        &self,
        queries: &[f32],
        k: usize,
        params: &SearchParams,
    ) -> Result<Vec<Vec<Neighbor>>> {
        Ok(self
            .search_raw(queries, k, params)?
            .into_iter()
            .map(|l| to_neighbors(l, self.metric))
            .collect())
    }

    /// As [`Index::search`], with internal distances (smaller is better, IP negated).
    pub(crate) fn search_raw(
        &self,
        queries: &[f32],
        k: usize,
        params: &SearchParams,
    ) -> Result<Vec<Vec<(f32, u32)>>> {
        let dim = self.dim;
        ensure!(
            queries.len().is_multiple_of(dim),
            "query descriptors of {} values do not fit dimension {dim}",
            queries.len()
        );
        let nq = queries.len() / dim;
        let k = k.min(self.ntotal);
        if nq == 0 || k == 0 {
            return Ok(vec![Vec::new(); nq]);
        }
        let s = self.shards.len() as u32;
        let global = |si: usize, list: Vec<(f32, u32)>| -> Vec<(f32, u32)> {
            list.into_iter()
                .map(|(d, l)| (d, l * s + si as u32))
                .collect()
        };
        if self.spec == IndexSpec::Flat {
            let per_shard: Vec<Vec<Vec<(f32, u32)>>> = self
                .shards
                .par_iter()
                .enumerate()
                .map(|(si, sh)| match sh {
                    Shard::Flat { data, norms } if !data.is_empty() => {
                        Ok(exact_scan(data, norms, dim, queries, k, self.metric)?
                            .into_iter()
                            .map(|l| global(si, l))
                            .collect())
                    }
                    _ => Ok(vec![Vec::new(); nq]),
                })
                .collect::<Result<_>>()?;
            return Ok((0..nq)
                .map(|qi| merge(per_shard.iter().map(|p| p[qi].clone()), k))
                .collect());
        }
        // Query chunks bound the batched PQ tables (chunk × m × 256 floats).
        let mut out = Vec::with_capacity(nq);
        for qc in queries.chunks(QUERY_CHUNK * dim) {
            let cnq = qc.len() / dim;
            let probes = match &self.coarse {
                Some(c) => c.probe(qc, self.metric, params.nprobe.max(1))?,
                None => Vec::new(),
            };
            let tables = self.query_tables(qc);
            let w = tables.len() / cnq;
            let jobs: Vec<Vec<(f32, u32)>> = (0..cnq * s as usize)
                .into_par_iter()
                .map(|j| {
                    let (qi, si) = (j / s as usize, j % s as usize);
                    let q = &qc[qi * dim..(qi + 1) * dim];
                    let job = Job {
                        q,
                        probes: probes.get(qi).map_or(&[][..], |p| p),
                        table: &tables[qi * w..(qi + 1) * w],
                    };
                    let local = self.search_shard(&self.shards[si], &job, k, params);
                    if s == 1 {
                        local
                    } else {
                        global(si, local)
                    }
                })
                .collect();
            if s == 1 {
                out.extend(jobs);
            } else {
                out.extend(jobs.chunks(s as usize).map(|c| merge(c.iter().cloned(), k)));
            }
        }
        Ok(out)
    }

    /// The PQ lookup tables every list of a query shares, for a chunk of queries (empty when
    /// there are none: no PQ, or L2 residuals without a precomputed term).
    fn query_tables(&self, qc: &[f32]) -> Vec<f32> {
        let Some(pq) = &self.pq else {
            return Vec::new();
        };
        match (self.spec, self.metric, &self.term2) {
            (IndexSpec::Pq { .. }, Metric::L2, _) => pq.query_tables(qc, true, 1.0),
            // ⟨q, c + r⟩ = ⟨q, c⟩ + Σ ⟨q_m, p_m⟩: one table for every list.
            (_, Metric::InnerProduct, _) => pq.query_tables(qc, false, 1.0),
            (_, Metric::L2, Term2::None) => Vec::new(),
            // ‖q − c − r‖² = ‖q − c‖² + Σ (term2 − 2⟨q_m, p_m⟩).
            (_, Metric::L2, _) => pq.query_tables(qc, false, 2.0),
        }
    }

    /// Top-k of one query in one shard (local ids).
    fn search_shard(
        &self,
        shard: &Shard,
        job: &Job<'_>,
        k: usize,
        params: &SearchParams,
    ) -> Vec<(f32, u32)> {
        let (q, probes) = (job.q, job.probes);
        let mut top = TopK::new(k);
        let dim = self.dim;
        match shard {
            Shard::Flat { .. } => unreachable!("Flat is searched by the exact scan"),
            Shard::Hnsw { data, graph } => {
                return graph.search(
                    Space {
                        data,
                        dim,
                        metric: self.metric,
                    },
                    q,
                    k,
                    params.ef_search,
                )
            }
            Shard::Pq { codes } => {
                let pq = self.pq.as_ref().expect("PQ index has a quantizer");
                pq::scan(codes, pq.m, job.table, 0.0, &mut top, |i| i as u32);
            }
            Shard::IvfFlat(lists) => {
                for &(_, l) in probes {
                    let list = &lists[l as usize];
                    let mut rows = list.data.chunks_exact(4 * dim);
                    for (b, r) in rows.by_ref().enumerate() {
                        let four = [0, 1, 2, 3].map(|i| &r[i * dim..(i + 1) * dim]);
                        let d = match self.metric {
                            Metric::InnerProduct => dot4(q, four).map(|v| -v),
                            Metric::L2 => l2sq4(q, four),
                        };
                        for (i, &d) in d.iter().enumerate() {
                            top.push(d, list.ids[4 * b + i]);
                        }
                    }
                    let done = list.ids.len() / 4 * 4;
                    for (row, &id) in rows.remainder().chunks_exact(dim).zip(&list.ids[done..]) {
                        let d = match self.metric {
                            Metric::InnerProduct => -dot(q, row),
                            Metric::L2 => l2sq(q, row),
                        };
                        top.push(d, id);
                    }
                }
            }
            Shard::IvfPq(lists) => self.scan_ivfpq(lists, job, &mut top),
        }
        top.into_sorted()
    }

    fn scan_ivfpq(&self, lists: &[List<u8>], job: &Job<'_>, top: &mut TopK) {
        let (q, probes, q_tab) = (job.q, job.probes, job.table);
        let pq = self.pq.as_ref().expect("IVFPQ index has a quantizer");
        let coarse = self
            .coarse
            .as_ref()
            .expect("IVFPQ index has a coarse quantizer");
        let (m, w) = (pq.m, pq.m * KSUB);
        // Per-list tables are only built for L2 (allocated once per job, not per list).
        let (mut tab, mut cent) = match self.metric {
            Metric::L2 => (vec![0f32; w], vec![0f32; self.dim]),
            Metric::InnerProduct => (Vec::new(), Vec::new()),
        };
        for &(d0, l) in probes {
            let list = &lists[l as usize];
            if list.ids.is_empty() {
                continue;
            }
            let (table, bias) = match (self.metric, &self.term2) {
                (Metric::InnerProduct, _) => (q_tab, d0),
                (Metric::L2, Term2::Ivf(t2)) => {
                    add_into(&mut tab, &t2[l as usize * w..(l as usize + 1) * w], q_tab);
                    (&tab[..], d0)
                }
                (Metric::L2, Term2::Imi(t2)) => {
                    let k = 1usize
                        << (if let Coarse::Imi { bits, .. } = coarse {
                            *bits
                        } else {
                            0
                        });
                    let (i, j, hw) = (l as usize / k, l as usize % k, w / 2);
                    add_into(&mut tab[..hw], &t2[0][i * hw..(i + 1) * hw], &q_tab[..hw]);
                    add_into(&mut tab[hw..], &t2[1][j * hw..(j + 1) * hw], &q_tab[hw..]);
                    (&tab[..], d0)
                }
                (Metric::L2, Term2::None) => {
                    coarse.centroid(l as usize, &mut cent);
                    cent.iter_mut().zip(q).for_each(|(c, &v)| *c = v - *c);
                    pq.l2_table(&cent, &mut tab);
                    (&tab[..], 0.0)
                }
            };
            let ids = &list.ids;
            pq::scan(&list.data, m, table, bias, top, |i| ids[i]);
        }
    }
}

/// `out = a + b` elementwise (once per probed list of an L2 IVFPQ search, so worth AVX2).
fn add_into(out: &mut [f32], a: &[f32], b: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above), the only requirement of a
        // safe function compiled for it.
        return unsafe { add_into_avx2(out, a, b) };
    }
    add_body(out, a, b)
}

/// [`add_body`] compiled for AVX2: safe code, callable (unsafely) once the CPU is known to
/// have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn add_into_avx2(out: &mut [f32], a: &[f32], b: &[f32]) {
    add_body(out, a, b)
}

/// Inlined into each wrapper so that it is vectorised for that wrapper's features.
#[inline(always)]
fn add_body(out: &mut [f32], a: &[f32], b: &[f32]) {
    for ((o, x), y) in out.iter_mut().zip(a).zip(b) {
        *o = x + y;
    }
}
