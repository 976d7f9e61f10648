//! The pairs of a training batch for the multi-similarity loss (Wang et al., CVPR 2019),
//! and its miner, as GSV-Cities, MixVPR, BoQ and SALAD train with them
//! (pytorch-metric-learning's `MultiSimilarityMiner(epsilon=0.1)`): on the batch's cosine
//! similarities S, the miner keeps for each anchor the positive pairs with
//! `S_ap − ε < max S_an` and the negative pairs with `S_an + ε > min S_ap`. The loss itself
//! is the engine's (`engine::multi_similarity`).

use serde::{Deserialize, Serialize};

/// The loss's and miner's settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MultiSimilarity {
    /// α, the positives' scale (1).
    pub alpha: f32,
    /// β, the negatives' scale (50).
    pub beta: f32,
    /// λ, the similarity margin both terms are taken around (0 in GSV-Cities; 0.5 in the
    /// paper).
    pub base: f32,
    /// The miner's ε (0.1); `None` keeps every pair.
    pub epsilon: Option<f32>,
}

impl Default for MultiSimilarity {
    /// GSV-Cities': α 1, β 50, base 0, miner ε 0.1.
    fn default() -> Self {
        MultiSimilarity {
            alpha: 1.0,
            beta: 50.0,
            base: 0.0,
            epsilon: Some(0.1),
        }
    }
}

/// What each pair of a batch is to the loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pair {
    /// The same place.
    Positive,
    /// Different places.
    Negative,
    /// Neither (between the two distance thresholds, or an image with itself).
    Ignored,
}

/// The pairs of a batch of `n` units, row-major `n × n`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PairLabels {
    n: usize,
    pairs: Vec<Pair>,
}

impl PairLabels {
    /// Pairs by `label(i, j)` for `i ≠ j` (the diagonal is ignored).
    pub fn new(n: usize, label: impl Fn(usize, usize) -> Pair) -> PairLabels {
        let pairs = (0..n * n)
            .map(|k| match (k / n, k % n) {
                (i, j) if i == j => Pair::Ignored,
                (i, j) => label(i, j),
            })
            .collect();
        PairLabels { n, pairs }
    }

    /// Pairs of units labelled by place: the same label is a positive, another a negative.
    pub fn of_classes(classes: &[usize]) -> PairLabels {
        PairLabels::new(classes.len(), |i, j| match classes[i] == classes[j] {
            true => Pair::Positive,
            false => Pair::Negative,
        })
    }

    /// Units in the batch.
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// The pair `(i, j)`.
    pub fn get(&self, i: usize, j: usize) -> Pair {
        self.pairs[i * self.n + j]
    }
}

/// The pairs the loss used: positive and negative, each as (anchor, other).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Mined {
    /// Positive pairs.
    pub positives: Vec<(usize, usize)>,
    /// Negative pairs.
    pub negatives: Vec<(usize, usize)>,
}

/// The miner on similarities `s` (row-major n×n).
pub fn mine(s: &[f32], labels: &PairLabels, epsilon: Option<f32>) -> Mined {
    let n = labels.len();
    let mut out = Mined::default();
    for i in 0..n {
        let of = |kind: Pair| (0..n).filter(move |&j| labels.get(i, j) == kind);
        let row = &s[i * n..(i + 1) * n];
        let (keep_pos, keep_neg): (Vec<usize>, Vec<usize>) = match epsilon {
            None => (of(Pair::Positive).collect(), of(Pair::Negative).collect()),
            Some(eps) => {
                let hardest_neg = of(Pair::Negative).map(|j| row[j]).fold(f32::MIN, f32::max);
                let hardest_pos = of(Pair::Positive).map(|j| row[j]).fold(f32::MAX, f32::min);
                (
                    of(Pair::Positive)
                        .filter(|&j| row[j] - eps < hardest_neg)
                        .collect(),
                    of(Pair::Negative)
                        .filter(|&j| row[j] + eps > hardest_pos)
                        .collect(),
                )
            }
        };
        out.positives.extend(keep_pos.into_iter().map(|j| (i, j)));
        out.negatives.extend(keep_neg.into_iter().map(|j| (i, j)));
    }
    out
}
