//! Test-time methods (thesis §4.7; DVGB's `--test_method`): how a query is turned into one or
//! more descriptors, and how the retrieval results of several crops are merged. The database
//! side always uses `hard_resize`.
//!
//! The merging rules are pure functions of per-crop neighbour lists ([`nearest_crop`],
//! [`majority_voting`]) and work for any number of results `k`; DVGB reshapes to a
//! hard-coded 20 and is only right when `max(recall_values) == 20`.

use crate::aggregate::l2_normalize;
use crate::index::{Metric, Neighbor};
use anyhow::{bail, Result};
use serde::Serialize;
use std::collections::HashMap;

/// DVGB's default `--majority_weight`.
pub const DEFAULT_MAJORITY_WEIGHT: f32 = 0.01;
/// Top-n windows of the majority vote (DVGB's `top1`, `top5`, `top10`), applied in order.
pub const VOTING_WINDOWS: [usize; 3] = [1, 5, 10];

/// How queries are prepared and their results combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TestMethod {
    /// Anisotropic resize to the database input size (the default).
    #[default]
    HardResize,
    /// Aspect ratio kept, shorter side = the database's shorter side, one query per batch.
    SingleQuery,
    /// The largest central crop with the database aspect ratio, at the database size.
    CentralCrop,
    /// Mean of the descriptors of five square crops (side = database shorter side), then L2.
    FiveCrops,
    /// Five crops each retrieve; each database image keeps its best distance.
    NearestCrop,
    /// Five crops each retrieve; candidates several crops agree on are promoted.
    MajorityVoting,
}

impl TestMethod {
    /// All methods, in the thesis's order.
    pub const ALL: [TestMethod; 6] = [
        TestMethod::HardResize,
        TestMethod::SingleQuery,
        TestMethod::CentralCrop,
        TestMethod::FiveCrops,
        TestMethod::NearestCrop,
        TestMethod::MajorityVoting,
    ];

    /// The CLI / JSON name.
    pub fn name(self) -> &'static str {
        match self {
            TestMethod::HardResize => "hard_resize",
            TestMethod::SingleQuery => "single_query",
            TestMethod::CentralCrop => "central_crop",
            TestMethod::FiveCrops => "five_crops",
            TestMethod::NearestCrop => "nearest_crop",
            TestMethod::MajorityVoting => "majority_voting",
        }
    }

    /// True when each crop retrieves on its own (one descriptor per crop, merged results).
    pub fn retrieves_per_crop(self) -> bool {
        matches!(self, TestMethod::NearestCrop | TestMethod::MajorityVoting)
    }

    /// How many neighbours each descriptor of a query must retrieve so that merging gives
    /// the exact top `k`: the vote looks at the top 10 of every crop whatever `k` is.
    pub fn search_depth(self, k: usize) -> usize {
        match self {
            TestMethod::MajorityVoting => k.max(VOTING_WINDOWS[VOTING_WINDOWS.len() - 1]),
            _ => k,
        }
    }
}

impl std::fmt::Display for TestMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for TestMethod {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        // DVGB's parser names (`maj_voting`) and README names (`five_crops_mean`) both work.
        Ok(match s.to_ascii_lowercase().replace('-', "_").as_str() {
            "hard_resize" => TestMethod::HardResize,
            "single_query" => TestMethod::SingleQuery,
            "central_crop" => TestMethod::CentralCrop,
            "five_crops" | "five_crops_mean" => TestMethod::FiveCrops,
            "nearest_crop" => TestMethod::NearestCrop,
            "majority_voting" | "maj_voting" => TestMethod::MajorityVoting,
            other => bail!(
                "unknown test method {other:?}: expected one of {}",
                TestMethod::ALL.map(TestMethod::name).join(", ")
            ),
        })
    }
}

/// A test method with its knob.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TestTimeOptions {
    /// The method.
    pub method: TestMethod,
    /// Distance decrease per vote of [`majority_voting`].
    pub majority_weight: f32,
}

impl Default for TestTimeOptions {
    fn default() -> Self {
        TestTimeOptions {
            method: TestMethod::HardResize,
            majority_weight: DEFAULT_MAJORITY_WEIGHT,
        }
    }
}

/// A score as a distance (lower is closer): squared L2 as is; for inner products of unit
/// descriptors `2 − 2·ip`, the squared L2 distance, so that the voting weight has FAISS
/// `IndexFlatL2`'s scale as in DVGB.
pub fn to_distance(score: f32, metric: Metric) -> f32 {
    match metric {
        Metric::L2 => score,
        Metric::InnerProduct => 2.0 - 2.0 * score,
    }
}

/// Inverse of [`to_distance`].
pub fn from_distance(distance: f32, metric: Metric) -> f32 {
    match metric {
        Metric::L2 => distance,
        Metric::InnerProduct => 1.0 - distance / 2.0,
    }
}

/// Sorts `(distance, crop, rank, neighbour)` entries by distance (ties: crop, then rank),
/// keeps the first entry of each database image and returns the best `k`.
fn unique_best(
    mut all: Vec<(f32, usize, usize, usize)>,
    k: usize,
    metric: Metric,
) -> Vec<Neighbor> {
    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let mut seen = std::collections::HashSet::new();
    all.into_iter()
        .filter(|e| seen.insert(e.3))
        .take(k)
        .map(|(d, _, _, index)| Neighbor {
            index,
            score: from_distance(d, metric),
        })
        .collect()
}

/// `nearest_crop`: every database image retrieved by any crop keeps its smallest distance;
/// the best `k` unique images. Exact when each list holds the crop's top `k`.
pub fn nearest_crop(lists: &[Vec<Neighbor>], k: usize, metric: Metric) -> Vec<Neighbor> {
    let all = lists
        .iter()
        .enumerate()
        .flat_map(|(c, l)| {
            l.iter()
                .enumerate()
                .map(move |(r, n)| (to_distance(n.score, metric), c, r, n.index))
        })
        .collect();
    unique_best(all, k, metric)
}

/// `majority_voting`, DVGB's `top_n_voting` for n = 1, 5, 10 in turn: an image found in the
/// top n of `count > 1` crops has each of those distances lowered by `weight × count / n`;
/// then as [`nearest_crop`]. Windows longer than a list use what the list has (the divisor
/// stays n). Exact when each list holds the crop's top [`TestMethod::search_depth`].
pub fn majority_voting(
    lists: &[Vec<Neighbor>],
    k: usize,
    weight: f32,
    metric: Metric,
) -> Vec<Neighbor> {
    let mut dist: Vec<Vec<f32>> = lists
        .iter()
        .map(|l| l.iter().map(|n| to_distance(n.score, metric)).collect())
        .collect();
    for n in VOTING_WINDOWS {
        let mut counts: HashMap<usize, usize> = HashMap::new();
        for l in lists {
            for nb in l.iter().take(n) {
                *counts.entry(nb.index).or_default() += 1;
            }
        }
        for (l, d) in lists.iter().zip(&mut dist) {
            for (nb, d) in l.iter().zip(d.iter_mut()).take(n) {
                let c = counts[&nb.index];
                if c > 1 {
                    *d -= weight * c as f32 / n as f32;
                }
            }
        }
    }
    let all = lists
        .iter()
        .zip(&dist)
        .enumerate()
        .flat_map(|(c, (l, d))| {
            l.iter()
                .zip(d)
                .enumerate()
                .map(move |(r, (nb, d))| (*d, c, r, nb.index))
        })
        .collect();
    unique_best(all, k, metric)
}

/// Mean of descriptors, L2-normalised (`five_crops`).
pub fn mean_descriptor(descs: &[Vec<f32>]) -> Vec<f32> {
    let dim = descs.first().map_or(0, Vec::len);
    let mut m = vec![0f32; dim];
    for d in descs {
        m.iter_mut().zip(d).for_each(|(a, b)| *a += b);
    }
    l2_normalize(&mut m);
    m
}

/// Merges the per-descriptor results of one query into its top `k`.
pub fn merge_results(
    lists: &[Vec<Neighbor>],
    k: usize,
    opts: &TestTimeOptions,
    metric: Metric,
) -> Vec<Neighbor> {
    match opts.method {
        TestMethod::MajorityVoting => majority_voting(lists, k, opts.majority_weight, metric),
        _ if lists.len() == 1 => lists[0].iter().take(k).copied().collect(),
        _ => nearest_crop(lists, k, metric),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A neighbour list from `(database index, score)` pairs.
    fn list(v: &[(usize, f32)]) -> Vec<Neighbor> {
        v.iter()
            .map(|&(index, score)| Neighbor { index, score })
            .collect()
    }

    fn ids(v: &[Neighbor]) -> Vec<usize> {
        v.iter().map(|n| n.index).collect()
    }

    /// Three crops, three results each, squared L2 distances.
    fn crops_a() -> Vec<Vec<Neighbor>> {
        vec![
            list(&[(7, 0.30), (2, 0.50), (9, 0.90)]),
            list(&[(2, 0.20), (7, 0.60), (4, 0.70)]),
            list(&[(4, 0.25), (1, 0.80), (7, 0.95)]),
        ]
    }

    #[test]
    fn nearest_crop_keeps_each_images_best_distance() {
        // Best per image: 2: 0.20, 4: 0.25, 7: 0.30, 1: 0.80, 9: 0.90.
        let r = nearest_crop(&crops_a(), 3, Metric::L2);
        assert_eq!(ids(&r), vec![2, 4, 7]);
        assert_eq!(r[0].score, 0.20);
        // k = 4 ≠ 20 and a list length of 3: no reshape assumption.
        assert_eq!(
            ids(&nearest_crop(&crops_a(), 4, Metric::L2)),
            vec![2, 4, 7, 1]
        );
        assert_eq!(nearest_crop(&crops_a(), 50, Metric::L2).len(), 5);
        assert!(nearest_crop(&[], 3, Metric::L2).is_empty());
    }

    #[test]
    fn nearest_crop_with_inner_products() {
        // ip 0.9 → d 0.2, ip 0.95 → d 0.1; image 3 keeps its better crop (0.95).
        let lists = vec![list(&[(3, 0.90), (5, 0.80)]), list(&[(3, 0.95), (6, 0.10)])];
        let r = nearest_crop(&lists, 3, Metric::InnerProduct);
        assert_eq!(ids(&r), vec![3, 5, 6]);
        assert!((r[0].score - 0.95).abs() < 1e-6, "{r:?}");
    }

    /// Hand-worked vote, weight 0.1, k = 3, lists of 3 (so the top-5/top-10 windows see 3):
    /// crop0 [7:.30, 2:.50, 9:.90], crop1 [7:.40, 2:.45, 4:.70], crop2 [4:.25, 1:.80, 2:.95].
    /// top1: 7 ×2 → −0.1·2/1: crop0 7 = .10, crop1 7 = .20.
    /// top5: 7 ×2 → −.04; 2 ×3 → −.06; 4 ×2 → −.04.
    /// top10: 7 → −.02; 2 → −.03; 4 → −.02.
    /// Final: 7 .04 (crop0), 4 .19 (crop2), 2 .36 (crop1), 1 .80, 9 .90 → [7, 4, 2].
    /// Without votes it would be [4 (.25), 7 (.30), 2 (.45)].
    #[test]
    fn majority_voting_promotes_agreed_candidates() {
        let lists = vec![
            list(&[(7, 0.30), (2, 0.50), (9, 0.90)]),
            list(&[(7, 0.40), (2, 0.45), (4, 0.70)]),
            list(&[(4, 0.25), (1, 0.80), (2, 0.95)]),
        ];
        let r = majority_voting(&lists, 3, 0.1, Metric::L2);
        assert_eq!(ids(&r), vec![7, 4, 2]);
        for (n, want) in r.iter().zip([0.04, 0.19, 0.36]) {
            assert!((n.score - want).abs() < 1e-5, "{r:?}");
        }
        assert_eq!(
            ids(&majority_voting(&lists, 5, 0.1, Metric::L2)),
            vec![7, 4, 2, 1, 9]
        );
        // No weight: the nearest-crop ranking.
        assert_eq!(
            ids(&majority_voting(&lists, 3, 0.0, Metric::L2)),
            vec![4, 7, 2]
        );
        assert_eq!(ids(&nearest_crop(&lists, 3, Metric::L2)), vec![4, 7, 2]);
    }

    /// Windows are positions, not "the first 20": with 12 results per crop (d = .40 + .05·rank)
    /// an image agreed on at rank 10 (the 11th) gets no vote; image 50, agreed on at rank 5
    /// with d = .66, gets only the top-10 vote: −1·2/10 → .46, passing ranks 2–4 (.50–.60)
    /// but not rank 1 (.45). Two crops, weight 1, k = 5 → [100, 200, 101, 201, 50].
    #[test]
    fn majority_voting_windows_for_long_lists() {
        let mk = |offset: usize| -> Vec<Neighbor> {
            let mut v: Vec<(usize, f32)> = (0..12)
                .map(|r| (100 * offset + r, 0.4 + 0.05 * r as f32))
                .collect();
            v[5] = (50, 0.66);
            v[10] = (60, 0.9);
            list(&v)
        };
        let lists = vec![mk(1), mk(2)];
        let r = majority_voting(&lists, 5, 1.0, Metric::L2);
        assert_eq!(ids(&r), vec![100, 200, 101, 201, 50]);
        assert!((r[4].score - 0.46).abs() < 1e-5, "{r:?}");
        let r = majority_voting(&lists, 30, 1.0, Metric::L2);
        let pos60 = r.iter().position(|n| n.index == 60).unwrap();
        assert!((r[pos60].score - 0.9).abs() < 1e-6);
        assert_eq!(r.len(), 22);
    }

    #[test]
    fn search_depth_covers_the_vote() {
        assert_eq!(TestMethod::MajorityVoting.search_depth(1), 10);
        assert_eq!(TestMethod::MajorityVoting.search_depth(25), 25);
        assert_eq!(TestMethod::NearestCrop.search_depth(3), 3);
    }

    #[test]
    fn five_crops_mean_is_normalised() {
        let m = mean_descriptor(&[vec![1.0, 0.0], vec![0.0, 1.0]]);
        let s = std::f32::consts::FRAC_1_SQRT_2;
        assert!((m[0] - s).abs() < 1e-6 && (m[1] - s).abs() < 1e-6, "{m:?}");
    }

    #[test]
    fn method_names_round_trip_and_accept_dvgb_spellings() {
        for m in TestMethod::ALL {
            assert_eq!(m.name().parse::<TestMethod>().unwrap(), m);
        }
        assert_eq!(
            "maj_voting".parse::<TestMethod>().unwrap(),
            TestMethod::MajorityVoting
        );
        assert_eq!(
            "five-crops".parse::<TestMethod>().unwrap(),
            TestMethod::FiveCrops
        );
        let e = "ten_crops".parse::<TestMethod>().unwrap_err().to_string();
        assert!(e.contains("majority_voting"), "{e}");
    }

    #[test]
    fn single_lists_are_cut_to_k() {
        let opts = TestTimeOptions::default();
        let r = merge_results(&crops_a()[..1], 2, &opts, Metric::L2);
        assert_eq!(ids(&r), vec![7, 2]);
    }
}
