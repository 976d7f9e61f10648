//! Optimisers as PyTorch defines them: Adam (β 0.9/0.999, ε 1e-8, no weight decay) and, as
//! DVGB's `--optim sgd`, SGD with momentum 0.9 and weight decay 0.001.

use serde::{Deserialize, Serialize};

/// DVGB's SGD momentum.
const SGD_MOMENTUM: f32 = 0.9;
/// DVGB's SGD weight decay.
const SGD_WEIGHT_DECAY: f32 = 0.001;
const ADAM_BETAS: (f32, f32) = (0.9, 0.999);
const ADAM_EPS: f32 = 1e-8;

/// Which optimiser.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum OptimKind {
    /// Adam.
    Adam,
    /// SGD with momentum.
    Sgd,
}

/// An optimiser's state (kept in the resume file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Optimizer {
    /// Which update rule.
    pub kind: OptimKind,
    /// Learning rate.
    pub lr: f32,
    /// Parameters from each index on (a sequence layer's after the head's, a fine-tuned
    /// backbone's after those) and their learning rate, in increasing index order.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lr_from: Vec<(usize, f32)>,
    /// Steps taken.
    pub steps: u64,
    /// First moments (Adam) or momentum buffer (SGD).
    pub m: Vec<f32>,
    /// Second moments (Adam only).
    pub v: Vec<f32>,
}

impl Optimizer {
    /// A fresh optimiser for `n` parameters.
    pub fn new(kind: OptimKind, lr: f32, n: usize) -> Self {
        Optimizer {
            kind,
            lr,
            lr_from: Vec::new(),
            steps: 0,
            m: vec![0.0; n],
            v: if kind == OptimKind::Adam {
                vec![0.0; n]
            } else {
                Vec::new()
            },
        }
    }

    /// The same, with parameters `from..` (up to the next such index) at learning rate `lr`.
    pub fn with_lr_from(mut self, from: usize, lr: f32) -> Self {
        self.lr_from.push((from, lr));
        self
    }

    /// The index ranges of `n` parameters and their learning rates, in order (looked up
    /// once a step, not once a parameter).
    fn ranges(&self, n: usize) -> Vec<(std::ops::Range<usize>, f32)> {
        let mut starts = vec![(0, self.lr)];
        starts.extend(self.lr_from.iter().map(|&(from, lr)| (from.min(n), lr)));
        (0..starts.len())
            .map(|k| {
                let end = starts.get(k + 1).map_or(n, |s| s.0);
                (starts[k].0..end.max(starts[k].0), starts[k].1)
            })
            .collect()
    }

    /// One update of `params` along `grad`.
    pub fn step(&mut self, params: &mut [f32], grad: &[f32]) {
        self.steps += 1;
        match self.kind {
            OptimKind::Adam => {
                let (b1, b2) = ADAM_BETAS;
                let t = self.steps as i32;
                let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
                for (range, lr) in self.ranges(params.len()) {
                    let step = lr / c1;
                    for i in range {
                        let g = grad[i];
                        self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
                        self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
                        let denom = (self.v[i] / c2).sqrt() + ADAM_EPS;
                        params[i] -= step * self.m[i] / denom;
                    }
                }
            }
            OptimKind::Sgd => {
                for (range, lr) in self.ranges(params.len()) {
                    for i in range {
                        let g = grad[i] + SGD_WEIGHT_DECAY * params[i];
                        // PyTorch: the first step's buffer is the gradient itself.
                        self.m[i] = if self.steps == 1 {
                            g
                        } else {
                            SGD_MOMENTUM * self.m[i] + g
                        };
                        params[i] -= lr * self.m[i];
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_and_sgd_first_steps_by_hand() {
        // Adam's first step moves each parameter by lr·sign(g) (bias-corrected m/√v = ±1).
        let mut p = [1.0f32, -2.0];
        let mut adam = Optimizer::new(OptimKind::Adam, 0.1, 2);
        adam.step(&mut p, &[0.5, -3.0]);
        assert!(
            (p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6,
            "{p:?}"
        );
        // SGD: buffer g + wd·p, then momentum.
        let mut q = [1.0f32];
        let mut sgd = Optimizer::new(OptimKind::Sgd, 0.1, 1);
        sgd.step(&mut q, &[1.0]);
        assert!((q[0] - (1.0 - 0.1 * 1.001)).abs() < 1e-6);
        let b = 1.001f32;
        let before = q[0];
        sgd.step(&mut q, &[1.0]);
        let g = 1.0 + 0.001 * before;
        assert!((q[0] - (before - 0.1 * (0.9 * b + g))).abs() < 1e-6);
        // A backbone's parameters after the head's move at their own rate.
        let mut r = [1.0f32, 1.0, 1.0];
        let mut two = Optimizer::new(OptimKind::Adam, 0.1, 3).with_lr_from(1, 0.01);
        two.step(&mut r, &[1.0, 1.0, -1.0]);
        let want = [0.9, 0.99, 1.01];
        assert!(
            r.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6),
            "{r:?}"
        );
        // A sequence layer between them at a third rate.
        let mut r = [1.0f32; 4];
        let mut three = Optimizer::new(OptimKind::Adam, 0.1, 4)
            .with_lr_from(1, 0.05)
            .with_lr_from(3, 0.01);
        three.step(&mut r, &[1.0, 1.0, -1.0, 1.0]);
        let want = [0.9, 0.95, 1.05, 0.99];
        assert!(
            r.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6),
            "{r:?}"
        );
    }
}
