//! Triplet mining as DVGB's `TripletsDataset` (`datasets_ws.py`): every `cache_refresh_rate`
//! queries, descriptors under the current weights pick each query's best positive (the
//! nearest hard positive) and its negatives (never a soft positive).

use std::collections::HashMap;

use anyhow::{ensure, Context, Result};
use serde::{Deserialize, Serialize};

use crate::dataset::{positives_within, ImageRecord};
use crate::rng::Rng;

/// How negatives are chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mining {
    /// The nearest of `neg_samples_num` random database images shared by the loop's queries.
    Partial,
    /// Descriptors of the whole database; per query the nearest of `neg_samples_num` random
    /// images plus that query's negatives of the previous loop.
    Full,
    /// Random database images.
    Random,
}

/// Mining settings (DVGB's names and defaults).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MiningOptions {
    /// The method.
    pub method: Mining,
    /// Random database images negatives are searched in (1000).
    pub neg_samples_num: usize,
    /// Negatives per query (10).
    pub negs_num_per_query: usize,
    /// Queries mined per loop (1000).
    pub cache_refresh_rate: usize,
}

/// The positives of the training queries that have a hard positive.
#[derive(Debug, Clone)]
pub struct MiningSet {
    /// Database size.
    pub database_len: usize,
    /// For each kept query: its index among all training queries.
    pub query_ids: Vec<usize>,
    /// For each kept query: database images within the hard-positive distance (non-empty).
    pub hard: Vec<Vec<usize>>,
    /// For each kept query: database images within the soft-positive distance (sorted).
    pub soft: Vec<Vec<usize>>,
    /// Queries dropped for having no hard positive.
    pub dropped: usize,
    /// The hard-positive distance in metres (`--train-positives-dist`).
    pub hard_dist: f64,
    /// The soft-positive distance: farther is a negative (`--val-positive-dist`).
    pub soft_dist: f64,
}

impl MiningSet {
    /// Positives of `queries` in `database` within `hard_dist` (hard) and `soft_dist` (soft)
    /// metres; queries without a hard positive are dropped, and none left is an error.
    pub fn new(
        database: &[ImageRecord],
        queries: &[ImageRecord],
        hard_dist: f64,
        soft_dist: f64,
    ) -> Result<MiningSet> {
        let hard_all = positives_within(database, queries, hard_dist);
        let soft_all = positives_within(database, queries, soft_dist.max(hard_dist));
        Self::from_positives(database.len(), hard_all, soft_all, (hard_dist, soft_dist))
            .with_context(|| format!("no training query has a database image within {hard_dist} m (--train-positives-dist): nothing to train on ({} queries, {} database images)", queries.len(), database.len()))
    }

    /// The set from each query's hard and soft positives (sorted database indices; a
    /// sequence's, for sequence training); queries without a hard positive are dropped,
    /// and none left is an error. `dists` are the (hard, soft) distances they were found
    /// within.
    pub fn from_positives(
        database_len: usize,
        hard_all: Vec<Vec<usize>>,
        soft_all: Vec<Vec<usize>>,
        (hard_dist, soft_dist): (f64, f64),
    ) -> Result<MiningSet> {
        let mut set = MiningSet {
            database_len,
            query_ids: Vec::new(),
            hard: Vec::new(),
            soft: Vec::new(),
            dropped: 0,
            hard_dist,
            soft_dist: soft_dist.max(hard_dist),
        };
        for (i, (h, s)) in hard_all.into_iter().zip(soft_all).enumerate() {
            if h.is_empty() {
                set.dropped += 1;
            } else {
                set.query_ids.push(i);
                set.hard.push(h);
                set.soft.push(s);
            }
        }
        ensure!(
            !set.hard.is_empty(),
            "no training query has a hard positive"
        );
        Ok(set)
    }

    /// Number of kept queries.
    pub fn len(&self) -> usize {
        self.hard.len()
    }

    /// Whether no query was kept (never, after [`MiningSet::new`]).
    pub fn is_empty(&self) -> bool {
        self.hard.is_empty()
    }
}

/// A query (index into the kept queries), its best positive and its negatives (database).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Triplet {
    /// Kept-query index.
    pub query: usize,
    /// Database index of the best positive.
    pub positive: usize,
    /// Database indices of the negatives, nearest first.
    pub negatives: Vec<usize>,
}

/// Unit descriptors of a loop's images, row by row.
pub struct Described {
    /// Descriptor dimension.
    pub dim: usize,
    /// Rows of the database images asked for, in their order.
    pub database: Vec<f32>,
    /// Rows of the queries asked for, in their order.
    pub queries: Vec<f32>,
}

/// `describe(database ids, kept-query ids)`: their descriptors under the current weights.
pub type Describe<'a> = dyn FnMut(&[usize], &[usize]) -> Result<Described> + 'a;

fn l2sq(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// The `k` candidates nearest to `q` (L2; ties by index), nearest first.
fn nearest<'a>(
    q: &[f32],
    candidates: &[usize],
    row: &dyn Fn(usize) -> &'a [f32],
    k: usize,
) -> Vec<usize> {
    let mut scored: Vec<(f32, usize)> = candidates.iter().map(|&i| (l2sq(q, row(i)), i)).collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    scored.into_iter().take(k).map(|(_, i)| i).collect()
}

/// `a \ b` as numpy's `setdiff1d` (sorted, unique); `b` sorted.
fn setdiff(a: &[usize], b: &[usize]) -> Vec<usize> {
    let mut out: Vec<usize> = a
        .iter()
        .copied()
        .filter(|i| b.binary_search(i).is_err())
        .collect();
    out.sort_unstable();
    out.dedup();
    out
}

/// One loop's triplets. `describe(db, queries)` returns the descriptors of those database
/// images and kept queries under the current weights; `neg_cache` (one list per kept query)
/// holds the previous loop's negatives for `full` mining.
pub fn mine(
    set: &MiningSet,
    opts: &MiningOptions,
    rng: &mut Rng,
    neg_cache: &mut [Vec<usize>],
    describe: &mut Describe,
) -> Result<Vec<Triplet>> {
    let n_db = set.database_len;
    let negs = opts.negs_num_per_query;
    ensure!(negs >= 1, "--negs-num-per-query must be at least 1");
    ensure!(
        opts.cache_refresh_rate >= 1,
        "--cache-refresh-rate must be at least 1"
    );
    let queries = rng.sample_indices(set.len(), opts.cache_refresh_rate.min(set.len()));
    let positives: Vec<usize> = queries.iter().flat_map(|&q| set.hard[q].clone()).collect();
    let sampled = match opts.method {
        Mining::Partial => rng.sample_indices(n_db, opts.neg_samples_num.min(n_db)),
        _ => Vec::new(),
    };
    let mut db: Vec<usize> = match opts.method {
        Mining::Full => (0..n_db).collect(),
        Mining::Partial => sampled.iter().chain(&positives).copied().collect(),
        Mining::Random => positives,
    };
    db.sort_unstable();
    db.dedup();
    let d = describe(&db, &queries)?;
    let dim = d.dim;
    let slot: HashMap<usize, usize> = db.iter().enumerate().map(|(s, &i)| (i, s)).collect();
    let row = |i: usize| -> &[f32] { &d.database[slot[&i] * dim..(slot[&i] + 1) * dim] };
    let mut out = Vec::with_capacity(queries.len());
    for (qs, &q) in queries.iter().enumerate() {
        let qd = &d.queries[qs * dim..(qs + 1) * dim];
        let positive = nearest(qd, &set.hard[q], &row, 1)[0];
        let soft = &set.soft[q];
        let negatives = match opts.method {
            Mining::Partial => nearest(qd, &setdiff(&sampled, soft), &row, negs),
            Mining::Full => {
                let fresh = rng.sample_indices(n_db, opts.neg_samples_num.min(n_db));
                let mut cand = setdiff(&fresh, soft);
                cand.extend(&neg_cache[q]);
                cand.sort_unstable();
                cand.dedup();
                let picked = nearest(qd, &cand, &row, negs);
                neg_cache[q] = picked.clone();
                picked
            }
            Mining::Random => {
                let drawn = rng.sample_indices(n_db, (negs + soft.len()).min(n_db));
                setdiff(&drawn, soft).into_iter().take(negs).collect()
            }
        };
        ensure!(
            negatives.len() == negs,
            "training query {} has only {} negative candidates (database images farther than the soft-positive \
             distance among those sampled), fewer than --negs-num-per-query {negs}: the database is too small",
            set.query_ids[q],
            negatives.len()
        );
        out.push(Triplet {
            query: q,
            positive,
            negatives,
        });
    }
    Ok(out)
}
