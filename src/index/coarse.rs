//! Coarse quantizers that split the database into inverted lists: a k-means IVF
//! quantizer, and the inverted multi-index (Babenko & Lempitsky 2012), whose cell is a pair
//! of centroids of the vector's two halves and whose `nprobe` best cells come from the
//! multi-sequence algorithm. Distances are internal ones: smaller is better (IP negated).

use super::exact::{row_norms, scan};
use super::pq::{KMEANS_ITERS, MAX_POINTS_PER_CENTROID};

/// Lloyd iterations of the IVF quantizer (FAISS's `IndexIVF` sets `cp.niter = 10`).
pub const IVF_KMEANS_ITERS: usize = 10;
use super::Metric;
use crate::aggregate::kmeans::kmeans;
use crate::rng::Rng;
use anyhow::Result;
use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashSet};

/// A trained coarse quantizer.
#[derive(Debug, Clone, PartialEq)]
pub enum Coarse {
    /// `nlist × dim` k-means centroids.
    Ivf {
        /// Vector dimension.
        dim: usize,
        /// Centroids, row-major.
        centroids: Vec<f32>,
        /// Their squared norms (derived).
        norms: Vec<f32>,
    },
    /// Two quantizers of `2^bits` centroids over the halves `[0, dim/2)` and `[dim/2, dim)`.
    Imi {
        /// Vector dimension.
        dim: usize,
        /// Bits per half.
        bits: u32,
        /// Centroids of each half, `2^bits × dim/2` each.
        halves: [Vec<f32>; 2],
        /// Their squared norms (derived).
        norms: [Vec<f32>; 2],
    },
}

/// Rows of `data` (`n × dim`) sampled for training a quantizer of `k` centroids, as FAISS
/// does: at most `k × 256`, drawn without replacement.
pub fn training_sample(data: &[f32], dim: usize, k: usize, seed: u64) -> Vec<f32> {
    match training_rows(data.len() / dim, k, seed) {
        None => data.to_vec(),
        Some(pick) => pick
            .iter()
            .flat_map(|&i| data[i * dim..(i + 1) * dim].iter().copied())
            .collect(),
    }
}

/// The rows (ascending) [`training_sample`] takes out of `n`, or `None` when it takes all.
pub fn training_rows(n: usize, k: usize, seed: u64) -> Option<Vec<usize>> {
    let max = k.saturating_mul(MAX_POINTS_PER_CENTROID);
    if n <= max {
        return None;
    }
    let mut pick = Rng::new(seed).sample_indices(n, max);
    pick.sort_unstable();
    Some(pick)
}

impl Coarse {
    /// Wraps IVF centroids.
    pub fn ivf(dim: usize, centroids: Vec<f32>) -> Self {
        let norms = row_norms(&centroids, dim);
        Coarse::Ivf {
            dim,
            centroids,
            norms,
        }
    }

    /// Wraps IMI half centroids.
    pub fn imi(dim: usize, bits: u32, halves: [Vec<f32>; 2]) -> Self {
        let h = dim / 2;
        let norms = [row_norms(&halves[0], h), row_norms(&halves[1], h)];
        Coarse::Imi {
            dim,
            bits,
            halves,
            norms,
        }
    }

    /// k-means with `nlist` centroids on `sample` (`n × dim`), 10 iterations as FAISS's
    /// `IndexIVF`; spherical for inner product, as FAISS's IVF (unit centroids, so that cells
    /// are not skewed towards long centroids).
    pub fn train_ivf(
        sample: &[f32],
        dim: usize,
        nlist: usize,
        metric: Metric,
        seed: u64,
    ) -> Result<Self> {
        let s = training_sample(sample, dim, nlist, seed);
        if metric == Metric::L2 {
            return Ok(Self::ivf(
                dim,
                kmeans(&s, dim, nlist, IVF_KMEANS_ITERS, seed)?,
            ));
        }
        // IP: spherical k-means as FAISS's IVF runs it (`cp.spherical` for inner product) —
        // random initial centroids (the crate's k-means with 0 iterations), then Lloyd steps
        // that assign by largest ⟨x, c⟩ and renormalise, so that cells picked by largest
        // ⟨q, c⟩ are the cells the clustering built.
        let mut c = kmeans(&s, dim, nlist, 0, seed)?;
        normalize_rows(&mut c, dim);
        for _ in 0..IVF_KMEANS_ITERS {
            spherical_step(&s, dim, &mut c)?;
        }
        Ok(Self::ivf(dim, c))
    }

    /// Two k-means of `2^bits` centroids on the halves of `sample`.
    pub fn train_imi(sample: &[f32], dim: usize, bits: u32, seed: u64) -> Result<Self> {
        let (k, h) = (1usize << bits, dim / 2);
        let s = training_sample(sample, dim, k, seed);
        let half = |i: usize| -> Vec<f32> {
            s.chunks_exact(dim)
                .flat_map(|r| r[i * h..(i + 1) * h].iter().copied())
                .collect()
        };
        let (a, b) = rayon::join(
            || kmeans(&half(0), h, k, KMEANS_ITERS, seed),
            || kmeans(&half(1), h, k, KMEANS_ITERS, seed.wrapping_add(1)),
        );
        Ok(Self::imi(dim, bits, [a?, b?]))
    }

    /// Number of inverted lists.
    pub fn nlist(&self) -> usize {
        match self {
            Coarse::Ivf { dim, centroids, .. } => centroids.len() / dim,
            Coarse::Imi { bits, .. } => 1 << (2 * bits),
        }
    }

    /// Writes the centroid of `list` into `out` (`dim` values).
    pub fn centroid(&self, list: usize, out: &mut [f32]) {
        match self {
            Coarse::Ivf { dim, centroids, .. } => {
                out.copy_from_slice(&centroids[list * dim..(list + 1) * dim])
            }
            Coarse::Imi {
                dim, bits, halves, ..
            } => {
                let (h, k) = (dim / 2, 1usize << bits);
                let (i, j) = (list / k, list % k);
                out[..h].copy_from_slice(&halves[0][i * h..(i + 1) * h]);
                out[h..].copy_from_slice(&halves[1][j * h..(j + 1) * h]);
            }
        }
    }

    /// The nearest list of every row of `x`.
    pub fn assign(&self, x: &[f32], metric: Metric) -> Result<Vec<u32>> {
        Ok(self
            .probe(x, metric, 1)?
            .into_iter()
            .map(|p| p.first().map_or(0, |c| c.1))
            .collect())
    }

    /// The `nprobe` nearest lists of every query, best first, with their internal
    /// distance (`‖q − c‖²` for L2, `−⟨q, c⟩` for IP).
    pub fn probe(
        &self,
        queries: &[f32],
        metric: Metric,
        nprobe: usize,
    ) -> Result<Vec<Vec<(f32, u32)>>> {
        match self {
            Coarse::Ivf {
                dim,
                centroids,
                norms,
            } => scan(centroids, norms, *dim, queries, nprobe, metric),
            Coarse::Imi {
                dim,
                bits,
                halves,
                norms,
            } => {
                let (h, k) = (dim / 2, 1usize << bits);
                let nprobe = nprobe.min(k * k);
                let split = |i: usize| -> Vec<f32> {
                    queries
                        .chunks_exact(*dim)
                        .flat_map(|r| r[i * h..(i + 1) * h].iter().copied())
                        .collect()
                };
                // Cells are ranked by L2 whatever the metric, as FAISS's MultiIndexQuantizer
                // does: the half centroids come from L2 k-means and are not unit vectors.
                // A cell among the nprobe best uses centroids among each half's nprobe best.
                let per_half = nprobe.min(k);
                let a = scan(&halves[0], &norms[0], h, &split(0), per_half, Metric::L2)?;
                let b = scan(&halves[1], &norms[1], h, &split(1), per_half, Metric::L2)?;
                Ok(a.iter()
                    .zip(&b)
                    .zip(queries.chunks_exact(*dim))
                    .map(|((a, b), q)| {
                        let mut cells = multi_sequence(a, b, nprobe, k as u32);
                        if metric == Metric::InnerProduct {
                            // −⟨q, c⟩ = (‖q − c‖² − ‖q‖² − ‖c‖²) / 2, the bias of the IP scan.
                            let qn: f32 = q.iter().map(|v| v * v).sum();
                            for c in &mut cells {
                                let (i, j) = (c.1 as usize / k, c.1 as usize % k);
                                c.0 = (c.0 - qn - norms[0][i] - norms[1][j]) / 2.0;
                            }
                        }
                        cells
                    })
                    .collect())
            }
        }
    }

    /// Bytes of the centroids (and their norms).
    pub fn memory_bytes(&self) -> usize {
        4 * match self {
            Coarse::Ivf {
                centroids, norms, ..
            } => centroids.len() + norms.len(),
            Coarse::Imi { halves, norms, .. } => {
                halves[0].len() + halves[1].len() + norms[0].len() + norms[1].len()
            }
        }
    }
}

fn normalize_rows(c: &mut [f32], dim: usize) {
    for r in c.chunks_exact_mut(dim) {
        let n = r.iter().map(|v| v * v).sum::<f32>().sqrt();
        if n > 0.0 {
            r.iter_mut().for_each(|v| *v /= n);
        }
    }
}

/// One Lloyd step of spherical k-means: assign by largest ⟨x, c⟩, average, normalise.
fn spherical_step(x: &[f32], dim: usize, c: &mut [f32]) -> Result<()> {
    let labels = scan(c, &[], dim, x, 1, Metric::InnerProduct)?;
    let k = c.len() / dim;
    let mut sums = vec![0f64; k * dim];
    let mut counts = vec![0usize; k];
    for (r, l) in x.chunks_exact(dim).zip(&labels) {
        let j = l[0].1 as usize;
        counts[j] += 1;
        sums[j * dim..(j + 1) * dim]
            .iter_mut()
            .zip(r)
            .for_each(|(s, &v)| *s += f64::from(v));
    }
    for j in (0..k).filter(|&j| counts[j] > 0) {
        for (o, &s) in c[j * dim..(j + 1) * dim]
            .iter_mut()
            .zip(&sums[j * dim..(j + 1) * dim])
        {
            *o = s as f32;
        }
    }
    normalize_rows(c, dim);
    Ok(())
}

/// The `n` smallest sums `a[i] + b[j]` of two sorted lists, as cells `i·k + j` (ids are
/// the lists' centroid indices). Both metrics' distances are additive over the halves.
fn multi_sequence(a: &[(f32, u32)], b: &[(f32, u32)], n: usize, k: u32) -> Vec<(f32, u32)> {
    let mut out = Vec::with_capacity(n);
    if a.is_empty() || b.is_empty() {
        return out;
    }
    let key = |i: usize, j: usize| (a[i].0 + b[j].0, i, j);
    // Max-heap of Reverse: pops the smallest sum; ties by position keep it deterministic.
    let mut heap = BinaryHeap::new();
    let mut seen = HashSet::new();
    let push =
        |heap: &mut BinaryHeap<_>, seen: &mut HashSet<(usize, usize)>, i: usize, j: usize| {
            if i < a.len() && j < b.len() && seen.insert((i, j)) {
                let (s, i, j) = key(i, j);
                heap.push(Reverse((OrdF32(s), i, j)));
            }
        };
    push(&mut heap, &mut seen, 0, 0);
    while out.len() < n {
        let Some(Reverse((OrdF32(s), i, j))) = heap.pop() else {
            break;
        };
        out.push((s, a[i].1 * k + b[j].1));
        push(&mut heap, &mut seen, i + 1, j);
        push(&mut heap, &mut seen, i, j + 1);
    }
    out
}

/// `f32` ordered by `total_cmp`, for heaps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct OrdF32(pub f32);
impl Eq for OrdF32 {}
impl PartialOrd for OrdF32 {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for OrdF32 {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&o.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multi_sequence_enumerates_sums_in_order() {
        let a = vec![(0.0, 3), (1.0, 0), (5.0, 1)];
        let b = vec![(0.5, 2), (0.6, 1), (4.0, 0)];
        let got = multi_sequence(&a, &b, 9, 4);
        let mut want: Vec<(f32, u32)> = a
            .iter()
            .flat_map(|x| b.iter().map(move |y| (x.0 + y.0, x.1 * 4 + y.1)))
            .collect();
        want.sort_by(|x, y| x.0.total_cmp(&y.0));
        assert_eq!(
            got.iter().map(|x| x.0).collect::<Vec<_>>(),
            want.iter().map(|x| x.0).collect::<Vec<_>>()
        );
        assert_eq!(got[0].1, 3 * 4 + 2);
    }

    #[test]
    fn imi_probe_matches_brute_force_over_cells() {
        let mut rng = Rng::new(4);
        let (dim, bits) = (8, 3);
        let data: Vec<f32> = (0..500 * dim).map(|_| rng.normal()).collect();
        let c = Coarse::train_imi(&data, dim, bits, 0).unwrap();
        assert_eq!(c.nlist(), 64);
        let q: Vec<f32> = (0..dim).map(|_| rng.normal()).collect();
        for metric in [Metric::L2, Metric::InnerProduct] {
            let got = c.probe(&q, metric, 10).unwrap().remove(0);
            let mut cent = vec![0f32; dim];
            let mut all: Vec<(f32, u32)> = (0..64)
                .map(|l| {
                    c.centroid(l, &mut cent);
                    let d = match metric {
                        Metric::L2 => cent.iter().zip(&q).map(|(a, b)| (a - b) * (a - b)).sum(),
                        Metric::InnerProduct => {
                            -cent.iter().zip(&q).map(|(a, b)| a * b).sum::<f32>()
                        }
                    };
                    (d, l as u32)
                })
                .collect();
            // Cells are ranked by L2 for both metrics...
            if metric == Metric::L2 {
                all.sort_by(|x, y| x.0.total_cmp(&y.0));
                let want: Vec<u32> = all[..10].iter().map(|x| x.1).collect();
                assert_eq!(got.iter().map(|x| x.1).collect::<Vec<_>>(), want);
            }
            // ...and carry their metric's distance.
            for &(d, l) in &got {
                let want = all.iter().find(|x| x.1 == l).unwrap().0;
                assert!((want - d).abs() < 1e-4, "{metric:?}: {want} vs {d}");
            }
        }
    }
}
