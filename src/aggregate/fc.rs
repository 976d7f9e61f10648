//! The fully connected layer DVGB appends to GeM with `--fc_output_dim` (Linear, then L2).

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use crate::rng::Rng;

/// `y = W·x + b`, with `W` stored row-major (`out_dim × in_dim`) as PyTorch's `nn.Linear`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Linear {
    /// Input dimension (the pooled channels).
    pub in_dim: usize,
    /// Output dimension (the descriptor size).
    pub out_dim: usize,
    /// `out_dim × in_dim` weights, row-major.
    #[serde(with = "super::packed")]
    pub weight: Vec<f32>,
    /// `out_dim` biases.
    #[serde(with = "super::packed")]
    pub bias: Vec<f32>,
}

impl Linear {
    /// PyTorch's default initialisation: weights and biases uniform in ±1/√in_dim.
    pub fn init(in_dim: usize, out_dim: usize, seed: u64) -> Result<Linear> {
        ensure!(
            in_dim > 0 && out_dim > 0,
            "the FC layer needs in and out dimensions > 0, got {in_dim} → {out_dim}"
        );
        let bound = 1.0 / (in_dim as f32).sqrt();
        let mut rng = Rng::new(seed);
        let mut draw =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.range_f32(-bound, bound)).collect() };
        let weight = draw(in_dim * out_dim);
        let bias = draw(out_dim);
        Ok(Linear {
            in_dim,
            out_dim,
            weight,
            bias,
        })
    }

    /// The identity on the first `min(in_dim, out_dim)` values, zero elsewhere: GeM + this FC
    /// ranks exactly as GeM, so training a head on a frozen backbone starts from what GeM
    /// already gives instead of from a random projection of it.
    pub fn identity(in_dim: usize, out_dim: usize) -> Result<Linear> {
        let mut fc = Linear::init(in_dim, out_dim, 0)?;
        fc.weight.iter_mut().for_each(|w| *w = 0.0);
        fc.bias.iter_mut().for_each(|b| *b = 0.0);
        for i in 0..in_dim.min(out_dim) {
            fc.weight[i * in_dim + i] = 1.0;
        }
        Ok(fc)
    }

    /// Checks that the weights have the stated shape and that the input fits.
    pub fn check(&self, input: usize) -> Result<()> {
        ensure!(
            self.weight.len() == self.in_dim * self.out_dim && self.bias.len() == self.out_dim,
            "FC layer has {} weights and {} biases, expected {}×{} and {}",
            self.weight.len(),
            self.bias.len(),
            self.out_dim,
            self.in_dim,
            self.out_dim
        );
        ensure!(
            input == self.in_dim,
            "the FC layer takes {} inputs but the pooled feature map has {input} channels",
            self.in_dim
        );
        Ok(())
    }

    /// `W·x + b` (x must have `in_dim` values; see [`check`](Self::check)).
    pub fn apply(&self, x: &[f32]) -> Vec<f32> {
        self.apply_rows(x, 1)
    }

    /// The layer on each of the `n` columns of `x` (`in_dim × n`, row-major, as a
    /// channel-major feature map): a 1×1 convolution, `out_dim × n`.
    pub fn apply_columns(&self, x: &[f32], n: usize) -> Vec<f32> {
        debug_assert_eq!(x.len(), n * self.in_dim);
        let mut y = super::matmul(
            faer::MatRef::from_row_major_slice(&self.weight, self.out_dim, self.in_dim),
            faer::MatRef::from_row_major_slice(x, self.in_dim, n),
        );
        for (row, b) in y.chunks_exact_mut(n).zip(&self.bias) {
            row.iter_mut().for_each(|v| *v += b);
        }
        y
    }

    /// The layer on each of `rows` row-major input rows (`rows × in_dim` → `rows × out_dim`),
    /// as one matrix product.
    pub fn apply_rows(&self, x: &[f32], rows: usize) -> Vec<f32> {
        debug_assert_eq!(x.len(), rows * self.in_dim);
        let mut y = super::matmul_abt(x, rows, self.in_dim, &self.weight, self.out_dim);
        for row in y.chunks_exact_mut(self.out_dim) {
            row.iter_mut().zip(&self.bias).for_each(|(v, b)| *v += b);
        }
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apply_hand_computed_and_shape_errors() {
        let fc = Linear {
            in_dim: 2,
            out_dim: 2,
            weight: vec![1.0, 2.0, -1.0, 0.5],
            bias: vec![0.5, 0.0],
        };
        assert_eq!(fc.apply(&[1.0, 2.0]), vec![5.5, 0.0]);
        // Rows at once: each row as on its own.
        assert_eq!(
            fc.apply_rows(&[1.0, 2.0, 0.0, -2.0], 2),
            vec![5.5, 0.0, -3.5, -1.0]
        );
        assert!(fc.check(2).is_ok());
        let e = fc.check(3).unwrap_err().to_string();
        assert!(
            e.contains("takes 2 inputs") && e.contains("3 channels"),
            "{e}"
        );
        let bad = Linear { bias: vec![], ..fc };
        assert!(bad.check(2).unwrap_err().to_string().contains("biases"));
        let init = Linear::init(16, 4, 1).unwrap();
        assert!(init.weight.iter().all(|w| w.abs() <= 0.25) && init.bias.len() == 4);
        assert_eq!(init, Linear::init(16, 4, 1).unwrap());
        assert!(Linear::init(0, 4, 1).is_err());
        let id = Linear::identity(3, 4).unwrap();
        assert_eq!(id.apply(&[1.0, -2.0, 3.0]), vec![1.0, -2.0, 3.0, 0.0]);
        assert_eq!(
            Linear::identity(3, 2).unwrap().apply(&[1.0, -2.0, 3.0]),
            vec![1.0, -2.0]
        );
    }
}
