//! PCA (optionally whitened) on global descriptors, as sklearn's `PCA` that DVGB fits on
//! database descriptors to shrink them.

use anyhow::{ensure, Result};
use faer::diag::Diag;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::svd::{svd, svd_scratch, ComputeSvdVectors};
use faer::Mat;
use serde::{Deserialize, Serialize};

use super::{l2_normalize, matmul_abt};

/// Variance floor relative to the largest component's, so that whitening a (near-)zero
/// variance component stays finite.
const REL_VAR_FLOOR: f64 = 1e-12;
/// Rows projected per block in [`Pca::apply_batch`] (bounds the centred copy).
const BLOCK_ROWS: usize = 1024;

/// A fitted projection from `in_dim` to `out_dim` dimensions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Pca {
    /// Training mean, `in_dim` values.
    pub mean: Vec<f32>,
    /// `out_dim`×`in_dim` row-major principal directions, by decreasing variance.
    pub components: Vec<f32>,
    /// Per component: `1/sqrt(variance)` if whitened, else 1.
    pub scale: Vec<f32>,
    /// Input dimension d.
    pub in_dim: usize,
    /// Output dimension D.
    pub out_dim: usize,
    /// Whether outputs are whitened.
    pub whiten: bool,
}

impl Pca {
    /// Fits on `descs` (n×`d`, row-major): centres, takes the top `out_dim` right singular
    /// vectors of the centred data (thin SVD, f64) with variances `s²/(n−1)`. Each
    /// component's largest-|value| entry is made positive, so fits are deterministic.
    /// Fails unless `1 <= out_dim <= min(n, d)`.
    pub fn fit(descs: &[f32], d: usize, out_dim: usize, whiten: bool) -> Result<Pca> {
        ensure!(d > 0, "PCA needs input dimension d > 0");
        ensure!(
            descs.len().is_multiple_of(d),
            "PCA input has {} values, not a multiple of d={d}",
            descs.len()
        );
        let n = descs.len() / d;
        ensure!(out_dim > 0, "PCA output dimension must be >= 1, got 0");
        ensure!(
            out_dim <= n.min(d),
            "PCA output dimension {out_dim} exceeds min(samples, input dimension) = min({n}, {d}) = {}",
            n.min(d)
        );
        ensure!(
            descs.iter().all(|v| v.is_finite()),
            "PCA input contains NaN or infinite values"
        );

        let mut mean = vec![0.0f64; d];
        for row in descs.chunks_exact(d) {
            mean.iter_mut()
                .zip(row)
                .for_each(|(m, &v)| *m += f64::from(v));
        }
        mean.iter_mut().for_each(|m| *m /= n as f64);
        let x = Mat::<f64>::from_fn(n, d, |i, j| f64::from(descs[i * d + j]) - mean[j]);

        // Only V is needed: skipping U saves an n×min(n,d) matrix.
        let size = n.min(d);
        let mut s = Diag::<f64>::zeros(size);
        let mut v = Mat::<f64>::zeros(d, size);
        let par = faer::get_global_parallelism();
        let scratch = svd_scratch::<f64>(
            n,
            d,
            ComputeSvdVectors::No,
            ComputeSvdVectors::Thin,
            par,
            Default::default(),
        );
        svd(
            x.as_ref(),
            s.as_mut(),
            None,
            Some(v.as_mut()),
            par,
            MemStack::new(&mut MemBuffer::new(scratch)),
            Default::default(),
        )
        .map_err(|e| anyhow::anyhow!("PCA: SVD did not converge: {e:?}"))?;

        let s = s.column_vector();
        let var: Vec<f64> = (0..out_dim)
            .map(|i| s[i] * s[i] / (n.max(2) - 1) as f64)
            .collect();
        // Singular values come sorted, so var[0] is the largest; all-zero data keeps scale 1.
        let floor = if var[0] > 0.0 {
            var[0] * REL_VAR_FLOOR
        } else {
            1.0
        };
        let mut components = Vec::with_capacity(out_dim * d);
        for i in 0..out_dim {
            let col = v.col(i);
            let lead = (0..d).fold(0, |b, j| if col[j].abs() > col[b].abs() { j } else { b });
            let sign = if col[lead] < 0.0 { -1.0 } else { 1.0 };
            components.extend((0..d).map(|j| (sign * col[j]) as f32));
        }
        let scale = var
            .iter()
            .map(|&v| {
                if whiten {
                    (1.0 / v.max(floor).sqrt()) as f32
                } else {
                    1.0
                }
            })
            .collect();
        Ok(Pca {
            mean: mean.into_iter().map(|m| m as f32).collect(),
            components,
            scale,
            in_dim: d,
            out_dim,
            whiten,
        })
    }

    /// `((descs − mean)·Wᵀ) * scale` for `n` rows, before the final L2: whitened training
    /// outputs have unit variance per component here.
    fn project_batch(&self, descs: &[f32], n: usize) -> Vec<f32> {
        let d = self.in_dim;
        assert_eq!(
            descs.len(),
            n * d,
            "PCA input has {} values, expected {n}×{d}",
            descs.len()
        );
        let mut out = Vec::with_capacity(n * self.out_dim);
        // Centred in blocks (not by subtracting mean·Wᵀ afterwards) to avoid cancellation.
        for block in descs.chunks(BLOCK_ROWS * d) {
            let rows = block.len() / d;
            let mut centred = block.to_vec();
            centred
                .chunks_exact_mut(d)
                .for_each(|r| r.iter_mut().zip(&self.mean).for_each(|(x, m)| *x -= m));
            let mut y = matmul_abt(&centred, rows, d, &self.components, self.out_dim);
            y.chunks_exact_mut(self.out_dim)
                .for_each(|r| r.iter_mut().zip(&self.scale).for_each(|(x, s)| *x *= s));
            out.extend(y);
        }
        out
    }

    /// Projects one descriptor and L2-normalises it. Panics if `desc.len() != in_dim`.
    pub fn apply(&self, desc: &[f32]) -> Vec<f32> {
        self.apply_batch(desc, 1)
    }

    /// Projects `n` row-major descriptors (n×`in_dim`) with one faer product per block of
    /// rows, L2-normalising each output row. Panics if `descs.len() != n * in_dim`.
    pub fn apply_batch(&self, descs: &[f32], n: usize) -> Vec<f32> {
        let mut y = self.project_batch(descs, n);
        y.chunks_exact_mut(self.out_dim).for_each(l2_normalize);
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// n points in 3-D with std 3, 1, 0.1 along an orthonormal basis whose first axis is
    /// (1,1,0)/√2, offset by (5,−2,1).
    fn anisotropic(n: usize, seed: u64) -> Vec<f32> {
        let s = std::f32::consts::FRAC_1_SQRT_2;
        let basis = [[s, s, 0.0], [s, -s, 0.0], [0.0, 0.0, 1.0]];
        let mut rng = Rng::new(seed);
        let mut out = Vec::with_capacity(n * 3);
        for _ in 0..n {
            let z = [3.0 * rng.normal(), rng.normal(), 0.1 * rng.normal()];
            out.extend(
                (0..3)
                    .map(|j| [5.0, -2.0, 1.0][j] + (0..3).map(|a| z[a] * basis[a][j]).sum::<f32>()),
            );
        }
        out
    }

    #[test]
    fn recovers_top_direction_with_sign_convention() {
        let data = anisotropic(2000, 1);
        let pca = Pca::fit(&data, 3, 2, false).unwrap();
        let s = std::f32::consts::FRAC_1_SQRT_2;
        // Top direction ±(1,1,0)/√2; both entries tie in |value|, the positive sign wins
        // unless noise tips it, so compare |cos|, then check the sign rule on its own.
        let c0 = &pca.components[0..3];
        assert!((c0[0] * s + c0[1] * s).abs() > 0.999, "{c0:?}");
        let c1 = &pca.components[3..6];
        assert!((c1[0] * s - c1[1] * s).abs() > 0.999, "{c1:?}");
        for c in pca.components.chunks(3) {
            let lead = c
                .iter()
                .copied()
                .fold(0.0f32, |m, v| if v.abs() > m.abs() { v } else { m });
            assert!(lead > 0.0, "{c:?}");
        }
        assert!((pca.mean[0] - 5.0).abs() < 0.3 && (pca.mean[1] + 2.0).abs() < 0.3);
        assert_eq!(pca.scale, vec![1.0, 1.0]);
        // Refitting gives the very same model.
        assert_eq!(pca, Pca::fit(&data, 3, 2, false).unwrap());
    }

    #[test]
    fn whitened_training_outputs_have_unit_variance() {
        // Both n > d and n < d (the 111 × 7168 shape of DVGB, scaled down).
        for (n, d) in [(500, 3), (20, 60)] {
            let mut rng = Rng::new(n as u64);
            let data: Vec<f32> = if d == 3 {
                anisotropic(n, 2)
            } else {
                (0..n * d)
                    .map(|i| rng.normal() * (1.0 + (i % d) as f32 / 10.0))
                    .collect()
            };
            let k = 3.min(n.min(d));
            let pca = Pca::fit(&data, d, k, true).unwrap();
            let y = pca.project_batch(&data, n);
            for comp in 0..k {
                let col: Vec<f64> = y.chunks(k).map(|r| r[comp] as f64).collect();
                let mean = col.iter().sum::<f64>() / n as f64;
                let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
                assert!(
                    mean.abs() < 1e-4 && (var - 1.0).abs() < 1e-3,
                    "n={n} d={d} comp {comp}: {mean} {var}"
                );
            }
            // Final outputs are unit vectors, and one row equals the batch's row.
            let out = pca.apply_batch(&data, n);
            for r in out.chunks(k) {
                assert!((r.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-5);
            }
            let one = pca.apply(&data[d..2 * d]);
            one.iter()
                .zip(&out[k..2 * k])
                .for_each(|(a, b)| assert!((a - b).abs() < 1e-5, "{a} vs {b}"));
        }
    }

    #[test]
    fn zero_variance_components_stay_finite_when_whitened() {
        // Points on a line in 3-D: components 2 and 3 have zero variance.
        let data: Vec<f32> = (0..10)
            .flat_map(|i| [i as f32, 2.0 * i as f32, 0.0])
            .collect();
        let pca = Pca::fit(&data, 3, 3, true).unwrap();
        assert!(pca.scale.iter().all(|s| s.is_finite()), "{:?}", pca.scale);
        assert!(pca.apply(&[1.0, 1.0, 1.0]).iter().all(|v| v.is_finite()));
        // Identical points: every variance is 0.
        let flat = Pca::fit(&[1.0; 12], 3, 2, true).unwrap();
        assert!(flat.apply(&[2.0, 0.0, 1.0]).iter().all(|v| v.is_finite()));
    }

    #[test]
    fn errors_name_their_limits() {
        let data = anisotropic(4, 3);
        let e = |r: Result<Pca>| r.unwrap_err().to_string();
        assert!(e(Pca::fit(&data, 3, 4, false))
            .contains("exceeds min(samples, input dimension) = min(4, 3) = 3"));
        assert!(e(Pca::fit(&data[..6], 3, 3, false)).contains("min(2, 3) = 2"));
        assert!(e(Pca::fit(&data, 3, 0, false)).contains("must be >= 1"));
        assert!(e(Pca::fit(&data, 0, 1, false)).contains("d > 0"));
        assert!(e(Pca::fit(&data[..5], 3, 1, false)).contains("not a multiple of d=3"));
        assert!(e(Pca::fit(&[f32::NAN, 0.0], 1, 1, false)).contains("NaN"));
    }
}
