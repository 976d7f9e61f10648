//! Product quantization (Jégou et al. 2011) with 8-bit codes: the vector is cut into `m`
//! sub-vectors, each replaced by the index of its nearest of 256 k-means centroids. Search
//! is asymmetric (ADC): the query stays exact, a table of its distances to every centroid
//! is built once, and a code's distance is the sum of `m` table lookups.

use super::exact::abt;
use super::topk::TopK;
use crate::aggregate::kmeans::kmeans;
use anyhow::{ensure, Result};
use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};
use rayon::prelude::*;

/// Centroids per sub-quantizer (8-bit codes).
pub const KSUB: usize = 256;
/// Training vectors per centroid kept by the sampler (FAISS's `max_points_per_centroid`).
pub const MAX_POINTS_PER_CENTROID: usize = 256;
/// Lloyd iterations (FAISS's default `niter`).
pub const KMEANS_ITERS: usize = 25;

/// A trained product quantizer.
#[derive(Debug, Clone, PartialEq)]
pub struct ProductQuantizer {
    /// Vector dimension.
    pub dim: usize,
    /// Sub-quantizers (code bytes per vector).
    pub m: usize,
    /// Dimension of each sub-vector.
    pub dsub: usize,
    /// `m × 256 × dsub` centroids.
    pub centroids: Vec<f32>,
    /// `m × 256` squared centroid norms.
    norms: Vec<f32>,
}

impl ProductQuantizer {
    /// Wraps trained centroids (`m × 256 × dim/m`), e.g. read back from a file.
    pub fn from_centroids(dim: usize, m: usize, centroids: Vec<f32>) -> Result<Self> {
        ensure!(
            m > 0 && dim.is_multiple_of(m),
            "PQ: M={m} does not divide dimension {dim}"
        );
        ensure!(
            centroids.len() == KSUB * dim,
            "PQ: {} centroid values for dimension {dim}",
            centroids.len()
        );
        let dsub = dim / m;
        let norms = centroids
            .chunks_exact(dsub)
            .map(|c| c.iter().map(|v| v * v).sum())
            .collect();
        Ok(ProductQuantizer {
            dim,
            m,
            dsub,
            centroids,
            norms,
        })
    }

    /// Trains `m` sub-quantizers on the rows of `data` (`n × dim`, n ≥ 256).
    pub fn train(data: &[f32], dim: usize, m: usize, seed: u64) -> Result<Self> {
        ensure!(
            m > 0 && dim.is_multiple_of(m),
            "PQ: M={m} does not divide dimension {dim}"
        );
        let n = data.len() / dim;
        ensure!(
            n >= KSUB,
            "PQ needs at least {KSUB} training vectors, got {n}"
        );
        let dsub = dim / m;
        let subs: Vec<Result<Vec<f32>>> = (0..m)
            .into_par_iter()
            .map(|q| {
                let sub: Vec<f32> = data
                    .chunks_exact(dim)
                    .flat_map(|r| r[q * dsub..(q + 1) * dsub].iter().copied())
                    .collect();
                kmeans(&sub, dsub, KSUB, KMEANS_ITERS, seed.wrapping_add(q as u64))
            })
            .collect();
        let mut centroids = Vec::with_capacity(KSUB * dim);
        for s in subs {
            centroids.extend(s?);
        }
        Self::from_centroids(dim, m, centroids)
    }

    /// Codes of the rows of `x` (`n × dim` → `n × m` bytes).
    pub fn encode(&self, x: &[f32]) -> Vec<u8> {
        const BLOCK: usize = 2048;
        let (dim, dsub) = (self.dim, self.dsub);
        let blocks: Vec<Vec<u8>> = x
            .par_chunks(BLOCK * dim)
            .map(|block| {
                let rows = block.len() / dim;
                let mut codes = vec![0u8; rows * self.m];
                for q in 0..self.m {
                    let sub: Vec<f32> = block
                        .chunks_exact(dim)
                        .flat_map(|r| r[q * dsub..(q + 1) * dsub].iter().copied())
                        .collect();
                    let cents = &self.centroids[q * KSUB * dsub..(q + 1) * KSUB * dsub];
                    let dots = abt(&sub, rows, cents, KSUB, dsub, -2.0);
                    let norms = &self.norms[q * KSUB..(q + 1) * KSUB];
                    for (i, row) in dots.chunks_exact(KSUB).enumerate() {
                        let mut best = (f32::INFINITY, 0u8);
                        for (j, (&d, &cn)) in row.iter().zip(norms).enumerate() {
                            if d + cn < best.0 {
                                best = (d + cn, j as u8);
                            }
                        }
                        codes[i * self.m + q] = best.1;
                    }
                }
                codes
            })
            .collect();
        blocks.concat()
    }

    /// Reconstructions of `codes` (`n × m` bytes → `n × dim`).
    pub fn decode(&self, codes: &[u8]) -> Vec<f32> {
        let mut out = Vec::with_capacity(codes.len() / self.m * self.dim);
        for code in codes.chunks_exact(self.m) {
            for (q, &c) in code.iter().enumerate() {
                let off = (q * KSUB + c as usize) * self.dsub;
                out.extend_from_slice(&self.centroids[off..off + self.dsub]);
            }
        }
        out
    }

    /// `out[q·256 + j] = −⟨x_q, c_qj⟩·scale`: inner-product table (negated, smaller is better).
    pub fn ip_table(&self, x: &[f32], scale: f32, out: &mut [f32]) {
        out.copy_from_slice(&self.query_tables(x, false, scale));
    }

    /// `out[q·256 + j] = ‖x_q − c_qj‖²`: squared-L2 table.
    pub fn l2_table(&self, x: &[f32], out: &mut [f32]) {
        out.copy_from_slice(&self.query_tables(x, true, 1.0));
    }

    /// Tables of a batch of queries (`nq × dim` → `nq × m × 256`): `−scale·⟨x_q, c_qj⟩`, or
    /// `‖x_q − c_qj‖²` when `l2`. One matrix product per sub-quantizer reads each codebook
    /// once per batch instead of once per query, which matters for large `dim × 256`
    /// codebooks (FAISS's `compute_distance_tables` does the same with BLAS).
    pub fn query_tables(&self, x: &[f32], l2: bool, scale: f32) -> Vec<f32> {
        let (dim, dsub, m, w) = (self.dim, self.dsub, self.m, self.m * KSUB);
        let nq = x.len() / dim;
        let alpha = if l2 { -2.0 } else { -scale };
        let mut out = vec![0f32; nq * w];
        // Rows of queries in parallel, each writing its own rows of `out`: per sub-quantizer,
        // the sub-vectors are gathered and multiplied by the codebook.
        let rows = nq.div_ceil(rayon::current_num_threads()).max(1);
        out.par_chunks_mut(rows * w)
            .zip(x.par_chunks(rows * dim))
            .for_each(|(o, xc)| {
                let r = xc.len() / dim;
                let (mut sub, mut t) = (vec![0f32; r * dsub], vec![0f32; r * KSUB]);
                for q in 0..m {
                    for (s, xr) in sub.chunks_exact_mut(dsub).zip(xc.chunks_exact(dim)) {
                        s.copy_from_slice(&xr[q * dsub..(q + 1) * dsub]);
                    }
                    let cents = &self.centroids[q * KSUB * dsub..(q + 1) * KSUB * dsub];
                    let a = MatRef::from_row_major_slice(&sub, r, dsub);
                    let b = MatRef::from_row_major_slice(cents, KSUB, dsub);
                    let dst = MatMut::from_row_major_slice_mut(&mut t, r, KSUB);
                    matmul(dst, Accum::Replace, a, b.transpose(), alpha, Par::Seq);
                    for (row, tr) in o.chunks_exact_mut(w).zip(t.chunks_exact(KSUB)) {
                        row[q * KSUB..(q + 1) * KSUB].copy_from_slice(tr);
                    }
                }
                if l2 {
                    for (row, xr) in o.chunks_exact_mut(w).zip(xc.chunks_exact(dim)) {
                        for (q, (t, xs)) in row
                            .chunks_exact_mut(KSUB)
                            .zip(xr.chunks_exact(dsub))
                            .enumerate()
                        {
                            let xn: f32 = xs.iter().map(|v| v * v).sum();
                            let norms = &self.norms[q * KSUB..(q + 1) * KSUB];
                            t.iter_mut().zip(norms).for_each(|(o, &cn)| *o += xn + cn);
                        }
                    }
                }
            });
        out
    }

    /// Squared norms of the centroids (`m × 256`).
    pub fn norms(&self) -> &[f32] {
        &self.norms
    }

    /// Bytes of the codebooks (centroids and their norms).
    pub fn memory_bytes(&self) -> usize {
        (self.centroids.len() + self.norms.len()) * 4
    }
}

/// Scans `codes` (`rows × m`), offering `bias + Σ_q tab[q][code_q]` for row `i` as id
/// `ids(i)`. Four rows at a time keep four independent sums in flight.
pub fn scan(
    codes: &[u8],
    m: usize,
    tab: &[f32],
    bias: f32,
    topk: &mut TopK,
    ids: impl Fn(usize) -> u32,
) {
    let (tab, _) = tab.as_chunks::<KSUB>();
    let tab = &tab[..m];
    match m {
        8 => scan_fixed::<8>(codes, tab, bias, topk, ids),
        16 => scan_fixed::<16>(codes, tab, bias, topk, ids),
        32 => scan_fixed::<32>(codes, tab, bias, topk, ids),
        64 => scan_fixed::<64>(codes, tab, bias, topk, ids),
        _ => {
            // Four rows at a time, as in `scan_fixed`, for the other values of M.
            let mut quads = codes.chunks_exact(4 * m);
            for (b, quad) in quads.by_ref().enumerate() {
                let (c0, rest) = quad.split_at(m);
                let (c1, rest) = rest.split_at(m);
                let (c2, c3) = rest.split_at(m);
                let mut s = [bias; 4];
                for (q, t) in tab.iter().enumerate() {
                    s[0] += t[c0[q] as usize];
                    s[1] += t[c1[q] as usize];
                    s[2] += t[c2[q] as usize];
                    s[3] += t[c3[q] as usize];
                }
                for (r, &d) in s.iter().enumerate() {
                    topk.push(d, ids(4 * b + r));
                }
            }
            let done = codes.len() / m / 4 * 4;
            for (i, code) in quads.remainder().chunks_exact(m).enumerate() {
                let d = code
                    .iter()
                    .zip(tab)
                    .fold(bias, |s, (&c, t)| s + t[c as usize]);
                topk.push(d, ids(done + i));
            }
        }
    }
}

fn scan_fixed<const M: usize>(
    codes: &[u8],
    tab: &[[f32; KSUB]],
    bias: f32,
    topk: &mut TopK,
    ids: impl Fn(usize) -> u32,
) {
    let tab: &[[f32; KSUB]; M] = tab.try_into().expect("M tables");
    let (rows, _) = codes.as_chunks::<M>();
    let mut quads = rows.chunks_exact(4);
    for (b, quad) in quads.by_ref().enumerate() {
        let mut s = [bias; 4];
        for q in 0..M {
            let t = &tab[q];
            s[0] += t[quad[0][q] as usize];
            s[1] += t[quad[1][q] as usize];
            s[2] += t[quad[2][q] as usize];
            s[3] += t[quad[3][q] as usize];
        }
        for (r, &d) in s.iter().enumerate() {
            if d < topk.threshold() {
                topk.push(d, ids(4 * b + r));
            }
        }
    }
    let done = rows.len() / 4 * 4;
    for (r, code) in quads.remainder().iter().enumerate() {
        let d = code
            .iter()
            .zip(tab)
            .fold(bias, |s, (&c, t)| s + t[c as usize]);
        topk.push(d, ids(done + r));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn tables_match_decoded_distances_and_codes_are_nearest() {
        let mut rng = Rng::new(9);
        let (dim, m, n) = (16, 4, 600);
        let data: Vec<f32> = (0..n * dim).map(|_| rng.normal()).collect();
        let pq = ProductQuantizer::train(&data, dim, m, 1).unwrap();
        let codes = pq.encode(&data);
        assert_eq!(codes.len(), n * m);
        let rec = pq.decode(&codes);
        // Quantization error is far below the data's variance.
        let err: f32 = data
            .iter()
            .zip(&rec)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f32>()
            / n as f32;
        assert!(err < 0.5 * dim as f32, "error {err}");
        let q: Vec<f32> = (0..dim).map(|_| rng.normal()).collect();
        let (mut ip, mut l2) = (vec![0f32; m * KSUB], vec![0f32; m * KSUB]);
        pq.ip_table(&q, 1.0, &mut ip);
        pq.l2_table(&q, &mut l2);
        for i in [0, 17, 599] {
            let r = &rec[i * dim..(i + 1) * dim];
            let code = &codes[i * m..(i + 1) * m];
            let want_ip: f32 = -r.iter().zip(&q).map(|(a, b)| a * b).sum::<f32>();
            let want_l2: f32 = r.iter().zip(&q).map(|(a, b)| (a - b) * (a - b)).sum();
            let got_ip: f32 = (0..m).map(|s| ip[s * KSUB + code[s] as usize]).sum();
            let got_l2: f32 = (0..m).map(|s| l2[s * KSUB + code[s] as usize]).sum();
            assert!((want_ip - got_ip).abs() < 1e-3 && (want_l2 - got_l2).abs() < 1e-3);
            // Each sub-code is the nearest centroid of its sub-vector.
            let x = &data[i * dim..(i + 1) * dim];
            let mut t = vec![0f32; m * KSUB];
            pq.l2_table(x, &mut t);
            for s in 0..m {
                let row = &t[s * KSUB..(s + 1) * KSUB];
                let best = row.iter().cloned().fold(f32::INFINITY, f32::min);
                assert!(row[code[s] as usize] <= best + 1e-4);
            }
        }
        // Batched tables equal the per-query ones.
        let two: Vec<f32> = q.iter().chain(&data[..dim]).copied().collect();
        for (l2, scale) in [(false, 1.0), (false, 2.0), (true, 1.0)] {
            let t = pq.query_tables(&two, l2, scale);
            for (i, x) in two.chunks_exact(dim).enumerate() {
                let mut want = vec![0f32; m * KSUB];
                if l2 {
                    pq.l2_table(x, &mut want);
                } else {
                    pq.ip_table(x, scale, &mut want);
                }
                let got = &t[i * m * KSUB..(i + 1) * m * KSUB];
                assert!(got.iter().zip(&want).all(|(a, b)| (a - b).abs() < 1e-4));
            }
        }
        // The fixed-M scan and the generic one agree.
        for mm in [4, 8, 16] {
            let pq = ProductQuantizer::train(&data, dim, mm, 2).unwrap();
            let codes = pq.encode(&data);
            let mut tab = vec![0f32; mm * KSUB];
            pq.l2_table(&q, &mut tab);
            let mut a = TopK::new(10);
            scan(&codes, mm, &tab, 0.5, &mut a, |i| i as u32);
            let mut b = TopK::new(10);
            for (i, code) in codes.chunks_exact(mm).enumerate() {
                b.push(
                    0.5 + (0..mm)
                        .map(|s| tab[s * KSUB + code[s] as usize])
                        .sum::<f32>(),
                    i as u32,
                );
            }
            let (a, b) = (a.into_sorted(), b.into_sorted());
            assert_eq!(
                a.iter().map(|x| x.1).collect::<Vec<_>>(),
                b.iter().map(|x| x.1).collect::<Vec<_>>()
            );
        }
    }
}
