//! Lloyd's k-means, as `faiss.Kmeans` runs it for DVGB's NetVLAD initialisation.

use anyhow::{ensure, Result};
use rayon::prelude::*;

use super::matmul_abt;
use crate::rng::Rng;

/// Rows per block in the assignment and update steps: bounds the n×k distance buffer and
/// gives rayon work items while keeping the summation order fixed (determinism).
const BLOCK_ROWS: usize = 4096;

/// Index of the nearest centroid for every row of `data` (n×dim), via
/// `‖x‖² + ‖c‖² − 2x·c`; `‖x‖²` is dropped since it does not change the argmin.
fn assign(data: &[f32], dim: usize, centroids: &[f32], k: usize) -> Vec<usize> {
    let c_norms: Vec<f32> = centroids
        .chunks_exact(dim)
        .map(|c| c.iter().map(|v| v * v).sum())
        .collect();
    let mut out = Vec::with_capacity(data.len() / dim);
    for block in data.chunks(BLOCK_ROWS * dim) {
        let rows = block.len() / dim;
        let dots = matmul_abt(block, rows, dim, centroids, k);
        out.extend(dots.chunks_exact(k).map(|row| {
            let mut best = (f32::INFINITY, 0);
            for (j, (&d, &cn)) in row.iter().zip(&c_norms).enumerate() {
                let dist = cn - 2.0 * d;
                if dist < best.0 {
                    best = (dist, j);
                }
            }
            best.1
        }));
    }
    out
}

/// Per-cluster coordinate sums (k×dim, f64) and member counts.
fn cluster_sums(data: &[f32], dim: usize, labels: &[usize], k: usize) -> (Vec<f64>, Vec<usize>) {
    let partials: Vec<(Vec<f64>, Vec<usize>)> = data
        .par_chunks(BLOCK_ROWS * dim)
        .zip(labels.par_chunks(BLOCK_ROWS))
        .map(|(block, labs)| {
            let mut sums = vec![0.0f64; k * dim];
            let mut counts = vec![0usize; k];
            for (x, &j) in block.chunks_exact(dim).zip(labs) {
                counts[j] += 1;
                sums[j * dim..(j + 1) * dim]
                    .iter_mut()
                    .zip(x)
                    .for_each(|(s, &v)| *s += f64::from(v));
            }
            (sums, counts)
        })
        .collect();
    // Combined in block order so that the result does not depend on scheduling.
    let mut sums = vec![0.0f64; k * dim];
    let mut counts = vec![0usize; k];
    for (s, c) in partials {
        sums.iter_mut().zip(&s).for_each(|(a, b)| *a += b);
        counts.iter_mut().zip(&c).for_each(|(a, b)| *a += b);
    }
    (sums, counts)
}

/// Gives every empty cluster a random point of the currently largest cluster (moving that
/// point's label and count); returns whether any cluster was empty.
fn reseed_empty(
    data: &[f32],
    dim: usize,
    labels: &mut [usize],
    counts: &mut [usize],
    centroids: &mut [f32],
    rng: &mut Rng,
) -> bool {
    let mut any = false;
    for j in 0..counts.len() {
        if counts[j] > 0 {
            continue;
        }
        // n >= k guarantees a cluster with >= 2 members while one is empty; ties go to
        // the lowest index.
        let largest = (0..counts.len())
            .max_by_key(|&i| (counts[i], std::cmp::Reverse(i)))
            .unwrap_or(0);
        let members: Vec<usize> = (0..labels.len())
            .filter(|&i| labels[i] == largest)
            .collect();
        let pick = members[rng.below(members.len())];
        centroids[j * dim..(j + 1) * dim].copy_from_slice(&data[pick * dim..(pick + 1) * dim]);
        labels[pick] = j;
        counts[largest] -= 1;
        counts[j] = 1;
        any = true;
    }
    any
}

/// Clusters the rows of `data` (n×`dim`, row-major) into `k` centroids (k×dim, row-major)
/// with `iters` Lloyd iterations from `k` distinct random points. A cluster left empty is
/// re-seeded with a random point of the currently largest cluster (faiss splits the
/// largest cluster too). Stops early once assignments no longer change (a fixed point).
/// Deterministic for a seed. Fails if `dim == 0`, `k == 0`, `n < k` or a value is not finite.
pub fn kmeans(data: &[f32], dim: usize, k: usize, iters: usize, seed: u64) -> Result<Vec<f32>> {
    ensure!(dim > 0, "k-means needs dim > 0");
    ensure!(
        data.len().is_multiple_of(dim),
        "k-means data has {} values, not a multiple of dim {dim}",
        data.len()
    );
    ensure!(k > 0, "k-means needs k >= 1");
    let n = data.len() / dim;
    ensure!(n >= k, "k-means needs at least k={k} points, got {n}");
    ensure!(
        data.iter().all(|v| v.is_finite()),
        "k-means data contains NaN or infinite values"
    );

    let mut rng = Rng::new(seed);
    let mut centroids: Vec<f32> = rng
        .sample_indices(n, k)
        .iter()
        .flat_map(|&i| data[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    let mut labels: Vec<usize> = Vec::new();
    let mut reseeded = true;
    for _ in 0..iters {
        let new_labels = assign(data, dim, &centroids, k);
        // Unchanged labels after a plain update reproduce the same centroids forever.
        if new_labels == labels && !reseeded {
            break;
        }
        labels = new_labels;
        let (sums, mut counts) = cluster_sums(data, dim, &labels, k);
        for j in 0..k {
            if counts[j] > 0 {
                let inv = 1.0 / counts[j] as f64;
                for (c, s) in centroids[j * dim..(j + 1) * dim]
                    .iter_mut()
                    .zip(&sums[j * dim..(j + 1) * dim])
                {
                    *c = (s * inv) as f32;
                }
            }
        }
        reseeded = reseed_empty(
            data,
            dim,
            &mut labels,
            &mut counts,
            &mut centroids,
            &mut rng,
        );
    }
    Ok(centroids)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `per` points around each of `centres` (dim 3), noise ±0.05, in shuffled order, with
    /// each point's centre index.
    fn blobs(centres: &[[f32; 3]], per: usize, seed: u64) -> (Vec<f32>, Vec<usize>) {
        let mut rng = Rng::new(seed);
        let mut pts: Vec<([f32; 3], usize)> = (0..centres.len() * per)
            .map(|i| {
                (
                    centres[i % centres.len()].map(|c| c + rng.range_f32(-0.05, 0.05)),
                    i % centres.len(),
                )
            })
            .collect();
        rng.shuffle(&mut pts);
        (
            pts.iter().flat_map(|p| p.0).collect(),
            pts.iter().map(|p| p.1).collect(),
        )
    }

    const CENTRES: [[f32; 3]; 4] = [
        [0.0, 0.0, 0.0],
        [5.0, 0.0, 0.0],
        [0.0, 5.0, 0.0],
        [0.0, 0.0, 5.0],
    ];

    fn assert_recovers(c: &[f32], centres: &[[f32; 3]], seed: u64) {
        for want in centres {
            let best = c
                .chunks_exact(3)
                .map(|g| {
                    g.iter()
                        .zip(want)
                        .map(|(a, b)| (a - b).powi(2))
                        .sum::<f32>()
                })
                .fold(f32::INFINITY, f32::min);
            assert!(
                best < 1e-3,
                "seed {seed}: no centroid near {want:?} in {c:?}"
            );
        }
    }

    #[test]
    fn recovers_well_separated_clusters() {
        // Two blobs: Lloyd's recovers them from any start (a centroid that takes half a
        // blob plus the other blob is pulled across to the other blob).
        let (data, _) = blobs(&CENTRES[..2], 50, 1);
        for seed in 0..10 {
            assert_recovers(
                &kmeans(&data, 3, 2, 100, seed).unwrap(),
                &CENTRES[..2],
                seed,
            );
        }
        // Four blobs: random starts can leave two centroids in one blob (a local minimum,
        // as in faiss); from every start with one point per blob it must find all four.
        let (data, labels) = blobs(&CENTRES, 50, 1);
        let mut tried = 0;
        for seed in 0..200 {
            let mut hit: Vec<usize> = Rng::new(seed)
                .sample_indices(200, 4)
                .iter()
                .map(|&i| labels[i])
                .collect();
            hit.sort_unstable();
            if hit == [0, 1, 2, 3] {
                assert_recovers(&kmeans(&data, 3, 4, 100, seed).unwrap(), &CENTRES, seed);
                tried += 1;
            }
        }
        assert!(tried >= 5, "only {tried} starts with one point per blob");
    }

    #[test]
    fn deterministic_per_seed() {
        let (data, _) = blobs(&CENTRES, 30, 2);
        // Few iterations so that different random starts stay visibly different.
        let a = kmeans(&data, 3, 7, 1, 11).unwrap();
        assert_eq!(a, kmeans(&data, 3, 7, 1, 11).unwrap());
        assert_ne!(a, kmeans(&data, 3, 7, 1, 12).unwrap());
    }

    #[test]
    fn empty_clusters_are_reseeded_from_the_largest() {
        // 1-D points; cluster 1 holds 3 of them, cluster 0 one, clusters 2 and 3 none.
        let data = [0.0, 5.0, 6.0, 7.0];
        let mut labels = vec![0, 1, 1, 1];
        let mut counts = vec![1, 3, 0, 0];
        let mut centroids = vec![0.0, 6.0, f32::NAN, f32::NAN];
        assert!(reseed_empty(
            &data,
            1,
            &mut labels,
            &mut counts,
            &mut centroids,
            &mut Rng::new(4)
        ));
        // Both empty clusters took distinct points of cluster 1, whose count fell to 1.
        assert_eq!(counts, vec![1, 1, 1, 1]);
        assert!([5.0, 6.0, 7.0].contains(&centroids[2]) && [5.0, 6.0, 7.0].contains(&centroids[3]));
        assert_ne!(centroids[2], centroids[3]);
        assert_eq!(
            labels[data.iter().position(|&v| v == centroids[2]).unwrap()],
            2
        );
        assert_eq!(
            labels[data.iter().position(|&v| v == centroids[3]).unwrap()],
            3
        );
        assert!(!reseed_empty(
            &data,
            1,
            &mut labels,
            &mut counts,
            &mut centroids,
            &mut Rng::new(4)
        ));
        // End to end with duplicated points (empty clusters from the first assignment on):
        // every centroid stays on a data point, none NaN.
        let data = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0];
        for seed in 0..10 {
            let c = kmeans(&data, 2, 3, 10, seed).unwrap();
            assert!(c.iter().all(|v| *v == 0.0 || *v == 1.0), "{c:?}");
        }
    }

    #[test]
    fn errors_name_their_cause() {
        let e = |r: Result<Vec<f32>>| r.unwrap_err().to_string();
        assert!(e(kmeans(&[1.0; 6], 2, 4, 10, 0)).contains("at least k=4 points, got 3"));
        assert!(e(kmeans(&[], 0, 1, 10, 0)).contains("dim > 0"));
        assert!(e(kmeans(&[1.0; 6], 2, 0, 10, 0)).contains("k >= 1"));
        assert!(e(kmeans(&[1.0; 5], 2, 1, 10, 0)).contains("not a multiple of dim 2"));
        assert!(e(kmeans(&[1.0, f32::NAN], 2, 1, 10, 0)).contains("NaN"));
    }
}
