//! Keeping the `k` smallest distances of a scan: candidates under the current threshold go
//! to a buffer of `2k`, which is cut back to `k` with a linear-time selection when full.
//! Cheaper than a binary heap when, as in a scan, most candidates are rejected by one compare.

use super::{Metric, Neighbor};

/// Total order on (distance, id): smaller distance first, ties by lower id.
#[inline]
pub fn cmp(a: &(f32, u32), b: &(f32, u32)) -> std::cmp::Ordering {
    a.0.total_cmp(&b.0).then(a.1.cmp(&b.1))
}

/// The `k` best `(distance, id)` pairs seen so far (smaller distance is better).
#[derive(Debug, Clone)]
pub struct TopK {
    k: usize,
    buf: Vec<(f32, u32)>,
    /// Distance of the current k-th best: a candidate at or above it cannot enter.
    worst: f32,
}

impl TopK {
    /// An empty collector of the `k` best.
    pub fn new(k: usize) -> Self {
        TopK {
            k,
            buf: Vec::with_capacity(2 * k.max(1)),
            worst: f32::INFINITY,
        }
    }

    /// Distance a candidate must beat to enter.
    #[inline]
    pub fn threshold(&self) -> f32 {
        self.worst
    }

    /// Offers one candidate. Equal distances keep the earlier one, so scans in id order
    /// break ties by the lower id.
    #[inline]
    pub fn push(&mut self, dist: f32, id: u32) {
        if dist < self.worst && self.k > 0 {
            self.buf.push((dist, id));
            if self.buf.len() >= 2 * self.k {
                self.shrink();
            }
        }
    }

    /// Offers `dists[i]` as id `first + i` for every `i`. Blocks of 32 with no value under
    /// the threshold are skipped after one vectorised comparison, which is most of them once
    /// the list has filled: that keeps selection cheap next to the distance computation.
    pub fn push_slice(&mut self, dists: &[f32], first: u32) {
        let mut chunks = dists.chunks_exact(32);
        let mut id = first;
        for c in chunks.by_ref() {
            if any_below(c, self.worst) {
                for (j, &d) in c.iter().enumerate() {
                    self.push(d, id + j as u32);
                }
            }
            id += 32;
        }
        for (j, &d) in chunks.remainder().iter().enumerate() {
            self.push(d, id + j as u32);
        }
    }

    fn shrink(&mut self) {
        let k = self.k;
        self.buf.select_nth_unstable_by(k - 1, cmp);
        self.buf.truncate(k);
        self.worst = self
            .buf
            .iter()
            .map(|c| c.0)
            .fold(f32::NEG_INFINITY, f32::max);
    }

    /// The best `k`, sorted.
    pub fn into_sorted(mut self) -> Vec<(f32, u32)> {
        self.buf.sort_unstable_by(cmp);
        self.buf.truncate(self.k);
        self.buf
    }
}

/// Whether any value of `c` is below `t` (no early exit, so it vectorises).
#[inline]
fn any_below(c: &[f32], t: f32) -> bool {
    c.iter().fold(false, |a, &d| a | (d < t))
}

/// Merges per-shard sorted lists (local ids already mapped to global ids) into the best `k`.
pub fn merge(lists: impl IntoIterator<Item = Vec<(f32, u32)>>, k: usize) -> Vec<(f32, u32)> {
    let mut all: Vec<(f32, u32)> = lists.into_iter().flatten().collect();
    if all.len() > k && k > 0 {
        all.select_nth_unstable_by(k - 1, cmp);
    }
    all.truncate(k);
    all.sort_unstable_by(cmp);
    all
}

/// Internal distances (smaller is better) back to the metric's score: IP is stored negated.
pub fn to_neighbors(list: Vec<(f32, u32)>, metric: Metric) -> Vec<Neighbor> {
    list.into_iter()
        .map(|(d, id)| Neighbor {
            index: id as usize,
            score: match metric {
                Metric::InnerProduct => -d,
                Metric::L2 => d.max(0.0),
            },
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    #[test]
    fn keeps_the_k_smallest_with_ties_by_id() {
        let mut rng = Rng::new(5);
        for k in [1, 3, 10, 50] {
            let vals: Vec<f32> = (0..1000).map(|_| (rng.below(200) as f32) / 7.0).collect();
            let mut t = TopK::new(k);
            for (i, &v) in vals.iter().enumerate() {
                t.push(v, i as u32);
            }
            let mut want: Vec<(f32, u32)> = vals
                .iter()
                .enumerate()
                .map(|(i, &v)| (v, i as u32))
                .collect();
            want.sort_by(cmp);
            want.truncate(k);
            let mut u = TopK::new(k);
            u.push_slice(&vals, 0);
            assert_eq!(t.into_sorted(), want);
            assert_eq!(u.into_sorted(), want);
        }
        assert!(TopK::new(0).into_sorted().is_empty());
        let m = merge(vec![vec![(1.0, 4), (3.0, 1)], vec![(1.0, 2), (2.0, 9)]], 3);
        assert_eq!(m, vec![(1.0, 2), (1.0, 4), (2.0, 9)]);
    }
}
