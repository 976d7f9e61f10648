//! Optimisers as PyTorch defines them: Adam (β 0.9/0.999, ε 1e-8, no weight decay) and, as
//! DVGB's `--optim sgd`, SGD with momentum 0.9 and weight decay 0.001.

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use crate::trainable::Layout;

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
    /// Parameter groups (a net layout's `seq`, `tail`) at their own learning rate.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub group_lr: Vec<(String, f32)>,
    /// The parameters the moments belong to (empty in a state written before vgloc kept
    /// it: such a state is refused).
    #[serde(default)]
    pub layout: Layout,
    /// Steps taken.
    pub steps: u64,
    /// First moments (Adam) or momentum buffer (SGD).
    pub m: Vec<f32>,
    /// Second moments (Adam only).
    pub v: Vec<f32>,
}

impl Optimizer {
    /// A fresh optimiser for the parameters of `layout`.
    pub fn new(kind: OptimKind, lr: f32, layout: Layout) -> Self {
        let n = layout.len();
        Optimizer {
            kind,
            lr,
            group_lr: Vec::new(),
            layout,
            steps: 0,
            m: vec![0.0; n],
            v: if kind == OptimKind::Adam {
                vec![0.0; n]
            } else {
                Vec::new()
            },
        }
    }

    /// The same, with the parameters of group `group` (`group.*`) at learning rate `lr`.
    pub fn with_group_lr(mut self, group: &str, lr: f32) -> Self {
        self.group_lr.push((group.to_string(), lr));
        self
    }

    /// Each parameter's range and learning rate (looked up once a step, not once a value).
    fn ranges(&self) -> Vec<(std::ops::Range<usize>, f32)> {
        (self.layout.slots().iter())
            .map(|s| {
                let group = s.name.split('.').next().unwrap_or("");
                let lr = (self.group_lr.iter())
                    .find(|(g, _)| g == group)
                    .map_or(self.lr, |&(_, lr)| lr);
                (s.range(), lr)
            })
            .collect()
    }

    /// Refuses to step parameters of another layout than the moments'.
    pub fn check(&self, layout: &Layout) -> Result<()> {
        ensure!(
            !self.layout.is_empty() || layout.is_empty(),
            "the optimiser's state has no parameter layout (a state written by an older \
             vgloc): train again without --resume"
        );
        layout.expect_same(&self.layout, "the optimiser's state")
    }

    /// One update of `params` along `grad`, both laid out as `layout`, which must be the
    /// moments' own.
    pub fn step(&mut self, layout: &Layout, params: &mut [f32], grad: &[f32]) -> Result<()> {
        self.check(layout)?;
        layout.check_len(params, "the parameter vector")?;
        layout.check_len(grad, "the gradient")?;
        self.steps += 1;
        match self.kind {
            OptimKind::Adam => {
                let (b1, b2) = ADAM_BETAS;
                let t = self.steps as i32;
                let (c1, c2) = (1.0 - b1.powi(t), 1.0 - b2.powi(t));
                for (range, lr) in self.ranges() {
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
                for (range, lr) in self.ranges() {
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
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A layout of `sizes` one-dimensional parameters, `group.p{i}`.
    fn layout(groups: &[(&str, usize)]) -> Layout {
        let mut l = Layout::default();
        for (i, &(g, n)) in groups.iter().enumerate() {
            l.push(&format!("{g}.p{i}"), &[n]);
        }
        l
    }

    #[test]
    fn adam_and_sgd_first_steps_by_hand() {
        // Adam's first step moves each parameter by lr·sign(g) (bias-corrected m/√v = ±1).
        let mut p = [1.0f32, -2.0];
        let two = layout(&[("head", 2)]);
        let mut adam = Optimizer::new(OptimKind::Adam, 0.1, two.clone());
        adam.step(&two, &mut p, &[0.5, -3.0]).unwrap();
        assert!(
            (p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6,
            "{p:?}"
        );
        // SGD: buffer g + wd·p, then momentum.
        let mut q = [1.0f32];
        let one = layout(&[("head", 1)]);
        let mut sgd = Optimizer::new(OptimKind::Sgd, 0.1, one.clone());
        sgd.step(&one, &mut q, &[1.0]).unwrap();
        assert!((q[0] - (1.0 - 0.1 * 1.001)).abs() < 1e-6);
        let b = 1.001f32;
        let before = q[0];
        sgd.step(&one, &mut q, &[1.0]).unwrap();
        let g = 1.0 + 0.001 * before;
        assert!((q[0] - (before - 0.1 * (0.9 * b + g))).abs() < 1e-6);
        // A backbone's parameters after the head's move at their own rate.
        let mut r = [1.0f32, 1.0, 1.0];
        let l = layout(&[("head", 1), ("tail", 2)]);
        let mut two = Optimizer::new(OptimKind::Adam, 0.1, l.clone()).with_group_lr("tail", 0.01);
        two.step(&l, &mut r, &[1.0, 1.0, -1.0]).unwrap();
        let want = [0.9, 0.99, 1.01];
        assert!(
            r.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6),
            "{r:?}"
        );
        // A sequence layer between them at a third rate.
        let mut r = [1.0f32; 4];
        let l = layout(&[("head", 1), ("seq", 2), ("tail", 1)]);
        let mut three = Optimizer::new(OptimKind::Adam, 0.1, l.clone())
            .with_group_lr("seq", 0.05)
            .with_group_lr("tail", 0.01);
        three.step(&l, &mut r, &[1.0, 1.0, -1.0, 1.0]).unwrap();
        let want = [0.9, 0.95, 1.05, 0.99];
        assert!(
            r.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6),
            "{r:?}"
        );
    }

    #[test]
    fn another_layout_is_refused_naming_the_parameter() {
        let l = layout(&[("head", 2), ("tail", 1)]);
        let mut adam = Optimizer::new(OptimKind::Adam, 0.1, l.clone());
        let other = layout(&[("head", 2), ("seq", 1)]);
        let e = adam.step(&other, &mut [0.0; 3], &[0.0; 3]).unwrap_err();
        assert!(
            e.to_string()
                .contains("state: parameter 1 is tail.p1 there, seq.p1 here"),
            "{e}"
        );
        let e = adam.step(&l, &mut [0.0; 3], &[0.0; 2]).unwrap_err();
        assert!(e.to_string().contains("the gradient has 2 values"), "{e}");
        assert_eq!(adam.steps, 0, "a refused step changes nothing");
        let old = Optimizer {
            layout: Layout::default(),
            ..adam.clone()
        };
        let e = old.check(&l).unwrap_err();
        assert!(e.to_string().contains("older vgloc"), "{e}");
    }
}
