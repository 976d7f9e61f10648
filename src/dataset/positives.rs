//! Ground truth: the database images within a distance threshold of each query, found
//! with a uniform grid so that large databases do not cost queries × database distances.

use super::ImageRecord;
use std::collections::HashMap;

/// For each query, the indices (ascending) of database images within `threshold` metres.
pub fn positives_within(
    database: &[ImageRecord],
    queries: &[ImageRecord],
    threshold: f64,
) -> Vec<Vec<usize>> {
    let cell = threshold.max(1e-9);
    let key = |e: f64, n: f64| ((e / cell).floor() as i64, (n / cell).floor() as i64);
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    for (i, r) in database.iter().enumerate() {
        grid.entry(key(r.tag.east, r.tag.north))
            .or_default()
            .push(i);
    }
    queries
        .iter()
        .map(|q| {
            let (cx, cy) = key(q.tag.east, q.tag.north);
            let mut hits: Vec<usize> = (cx - 1..=cx + 1)
                .flat_map(|x| (cy - 1..=cy + 1).map(move |y| (x, y)))
                .filter_map(|k| grid.get(&k))
                .flatten()
                .copied()
                .filter(|&i| database[i].tag.distance(&q.tag) <= threshold)
                .collect();
            hits.sort_unstable();
            hits
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::GeoTag;

    #[test]
    fn grid_matches_brute_force() {
        let mut rng = crate::rng::Rng::new(3);
        let mk = |e: f32, n: f32| {
            let name = format!("@{e}@{n}@.jpg");
            ImageRecord {
                path: name.clone().into(),
                tag: GeoTag::parse_file_name(&name).unwrap(),
            }
        };
        let db: Vec<_> = (0..300)
            .map(|_| mk(rng.range_f32(-200.0, 200.0), rng.range_f32(0.0, 300.0)))
            .collect();
        let q: Vec<_> = (0..50)
            .map(|_| mk(rng.range_f32(-200.0, 200.0), rng.range_f32(0.0, 300.0)))
            .collect();
        for t in [5.0, 25.0, 60.0] {
            let fast = positives_within(&db, &q, t);
            for (qi, qr) in q.iter().enumerate() {
                let brute: Vec<usize> = (0..db.len())
                    .filter(|&i| db[i].tag.distance(&qr.tag) <= t)
                    .collect();
                assert_eq!(fast[qi], brute);
            }
        }
        // Exactly at the threshold counts as positive.
        let p = positives_within(&[mk(0.0, 25.0)], &[mk(0.0, 0.0)], 25.0);
        assert_eq!(p, vec![vec![0]]);
    }
}
