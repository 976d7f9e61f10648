//! Exact k-NN: scores of a block of queries against a block of database rows come from one
//! faer matrix product; blocks run in parallel and their top-k lists are merged.

use super::simd::dot;
use super::topk::{merge, to_neighbors, TopK};
use super::Metric;
use anyhow::{bail, Result};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// One search hit.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Neighbor {
    /// Row of the database.
    pub index: usize,
    /// Inner product (higher is closer) or squared L2 distance (lower is closer).
    pub score: f32,
}

/// Database rows per block: large enough for an efficient product, small enough for cache.
const DB_BLOCK: usize = 4096;
/// Multiply-adds under which a search runs on the calling thread.
const SMALL_WORK: usize = 1 << 22;
/// Database values per block (4 MiB of f32).
const DB_BLOCK_FLOATS: usize = 1 << 20;
/// Queries per block: bounds the score buffer to QUERY_BLOCK × DB_BLOCK floats.
const QUERY_BLOCK: usize = 256;

/// The `k` nearest database rows of each query. `database` is `n×dim` row-major, `queries`
/// `nq×dim`. Results are ordered best first; ties are broken by the lower row index.
pub fn search(
    database: &[f32],
    dim: usize,
    queries: &[f32],
    k: usize,
    metric: Metric,
) -> Result<Vec<Vec<Neighbor>>> {
    let norms = match metric {
        Metric::L2 => row_norms(database, dim.max(1)),
        Metric::InnerProduct => Vec::new(),
    };
    Ok(scan(database, &norms, dim, queries, k, metric)?
        .into_iter()
        .map(|l| to_neighbors(l, metric))
        .collect())
}

/// `alpha · A·Bᵀ` for row-major `A` (`ra×dim`) and `B` (`rb×dim`), on the calling thread
/// (callers parallelise over blocks themselves).
pub(crate) fn abt(a: &[f32], ra: usize, b: &[f32], rb: usize, dim: usize, alpha: f32) -> Vec<f32> {
    let mut out = vec![0f32; ra * rb];
    if ra > 0 && rb > 0 && dim > 0 {
        let dst = MatMut::from_row_major_slice_mut(&mut out, ra, rb);
        let (am, bm) = (
            MatRef::from_row_major_slice(a, ra, dim),
            MatRef::from_row_major_slice(b, rb, dim),
        );
        matmul(dst, Accum::Replace, am, bm.transpose(), alpha, Par::Seq);
    }
    out
}

/// Per-query `(distance, row)` lists.
type Lists = Vec<Vec<(f32, u32)>>;

/// Squared norms of the rows of `data` (needed by L2 scans; computed once at build).
pub(crate) fn row_norms(data: &[f32], dim: usize) -> Vec<f32> {
    data.chunks_exact(dim).map(|r| dot(r, r)).collect()
}

/// Exact top-`k` as internal `(distance, row)` lists (IP negated, L2 squared distance).
/// `norms` are the rows' squared norms for L2 (ignored for IP).
pub(crate) fn scan(
    database: &[f32],
    norms: &[f32],
    dim: usize,
    queries: &[f32],
    k: usize,
    metric: Metric,
) -> Result<Vec<Vec<(f32, u32)>>> {
    if dim == 0 || !database.len().is_multiple_of(dim) || !queries.len().is_multiple_of(dim) {
        bail!("descriptor sizes do not match dimension {dim}");
    }
    let (n, nq) = (database.len() / dim, queries.len() / dim);
    let k = k.min(n);
    if nq == 0 || k == 0 {
        return Ok(vec![Vec::new(); nq]);
    }
    // For L2, rank by ‖x‖² − 2·q·x (= ‖q−x‖² − ‖q‖²), which keeps one product for both
    // metrics; ‖q‖² is added back at the end.
    // Jobs are (query block, database range); a range is scanned block by block with one
    // top-k per query, so its threshold tightens early and most scores are skipped.
    // Blocks of about 4 MiB of database (4096 rows at dim 256, 146 at 7168): a block of
    // 4096 NetVLAD rows would be 117 MB, two blocks for the whole database, one per thread.
    let rows = (DB_BLOCK_FLOATS / dim).clamp(64, DB_BLOCK);
    let n_blocks = n.div_ceil(rows);
    let jobs_wanted = 2 * rayon::current_num_threads();
    let ranges = n_blocks.min(jobs_wanted).max(1);
    // A small database (e.g. a coarse quantizer's centroids) is one range: split the queries
    // instead so that every thread has work.
    let q_block = nq
        .div_ceil(jobs_wanted.div_ceil(ranges))
        .clamp(8, QUERY_BLOCK);
    let q_blocks: Vec<usize> = (0..nq).step_by(q_block).collect();
    let jobs: Vec<(usize, usize)> = q_blocks
        .iter()
        .flat_map(|&q| (0..ranges).map(move |r| (q, r)))
        .collect();
    let job = |&(q0, r): &(usize, usize)| -> (usize, Lists) {
        let qn = (nq - q0).min(q_block);
        let qm = MatRef::from_row_major_slice(&queries[q0 * dim..(q0 + qn) * dim], qn, dim);
        let mut tops: Vec<TopK> = (0..qn).map(|_| TopK::new(k)).collect();
        let mut scores = vec![0f32; qn * rows.min(n)];
        let alpha = if metric == Metric::L2 { -2.0 } else { -1.0 };
        for b in (r * n_blocks / ranges)..((r + 1) * n_blocks / ranges) {
            let (d0, dn) = (b * rows, (n - b * rows).min(rows));
            let dm = MatRef::from_row_major_slice(&database[d0 * dim..(d0 + dn) * dim], dn, dim);
            let out = MatMut::from_row_major_slice_mut(&mut scores[..qn * dn], qn, dn);
            matmul(out, Accum::Replace, qm, dm.transpose(), alpha, Par::Seq);
            for (row, t) in scores[..qn * dn].chunks_mut(dn).zip(&mut tops) {
                if metric == Metric::L2 {
                    row.iter_mut()
                        .zip(&norms[d0..d0 + dn])
                        .for_each(|(s, &x)| *s += x);
                }
                t.push_slice(row, d0 as u32);
            }
        }
        (q0, tops.into_iter().map(TopK::into_sorted).collect())
    };
    // Below ~4 M multiply-adds, waking other threads costs more than it saves.
    let partial: Vec<(usize, Lists)> = if n * dim * nq < SMALL_WORK {
        jobs.iter().map(job).collect()
    } else {
        jobs.par_iter().map(job).collect()
    };
    let mut merged: Vec<Vec<(f32, u32)>> = vec![Vec::with_capacity(k * ranges); nq];
    for (q0, tops) in partial {
        for (i, t) in tops.into_iter().enumerate() {
            merged[q0 + i].extend(t);
        }
    }
    Ok(merged
        .into_iter()
        .enumerate()
        .map(|(qi, c)| {
            let mut best = merge([c], k);
            if metric == Metric::L2 {
                let q = &queries[qi * dim..(qi + 1) * dim];
                let qn = dot(q, q);
                best.iter_mut().for_each(|b| b.0 = (b.0 + qn).max(0.0));
            }
            best
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    fn brute(db: &[f32], dim: usize, q: &[f32], k: usize, metric: Metric) -> Vec<usize> {
        let mut s: Vec<(f64, usize)> = db
            .chunks(dim)
            .enumerate()
            .map(|(i, r)| {
                let v: f64 = match metric {
                    Metric::InnerProduct => -r
                        .iter()
                        .zip(q)
                        .map(|(a, b)| (*a as f64) * (*b as f64))
                        .sum::<f64>(),
                    Metric::L2 => r
                        .iter()
                        .zip(q)
                        .map(|(a, b)| ((*a - *b) as f64).powi(2))
                        .sum(),
                };
                (v, i)
            })
            .collect();
        s.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        s.into_iter().take(k).map(|x| x.1).collect()
    }

    #[test]
    fn matches_brute_force_across_blocks_and_metrics() {
        let mut rng = Rng::new(11);
        let dim = 24;
        // More rows than one block and more queries than one query block.
        let n = DB_BLOCK + 517;
        let nq = QUERY_BLOCK + 9;
        let db: Vec<f32> = (0..n * dim).map(|_| rng.normal()).collect();
        let q: Vec<f32> = (0..nq * dim).map(|_| rng.normal()).collect();
        for metric in [Metric::InnerProduct, Metric::L2] {
            let got = search(&db, dim, &q, 10, metric).unwrap();
            for (qi, hits) in got.iter().enumerate() {
                let want = brute(&db, dim, &q[qi * dim..(qi + 1) * dim], 10, metric);
                assert_eq!(
                    hits.iter().map(|h| h.index).collect::<Vec<_>>(),
                    want,
                    "{metric:?} query {qi}"
                );
            }
            if metric == Metric::L2 {
                let d0: f32 = db[got[0][0].index * dim..][..dim]
                    .iter()
                    .zip(&q[..dim])
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum();
                assert!((got[0][0].score - d0).abs() < 1e-3 * d0.max(1.0));
            }
        }
    }

    #[test]
    fn edge_cases() {
        let db = [1.0, 0.0, 0.0, 1.0, 0.7, 0.7];
        let hits = search(&db, 2, &[1.0, 0.1], 100, Metric::InnerProduct).unwrap();
        assert_eq!(
            hits[0].iter().map(|h| h.index).collect::<Vec<_>>(),
            vec![0, 2, 1]
        );
        assert!(search(&db, 2, &[1.0, 0.0], 0, Metric::L2).unwrap()[0].is_empty());
        assert!(search(&db, 4, &[1.0, 0.0], 1, Metric::L2).is_err());
        // Ties keep the lower index first.
        let tie = search(&[1.0, 1.0, 1.0], 1, &[1.0], 2, Metric::InnerProduct).unwrap();
        assert_eq!(
            tie[0].iter().map(|h| h.index).collect::<Vec<_>>(),
            vec![0, 1]
        );
    }
}
