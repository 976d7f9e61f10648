//! Place batches for the multi-similarity loss on `@E@N@` datasets, which have positions
//! instead of GSV-Cities' place labels. A *place* is a kept training query and `K − 1` of
//! its hard positives (database images within `--train-positives-dist`), drawn at random
//! (all of them when it has fewer); a batch is P places (`--train-batch-size`).
//!
//! The pairs of a batch's images are labelled by where they were taken, with the thresholds
//! the benchmark's triplets use: positive within the training distance, negative beyond the
//! evaluation distance (`--val-positive-dist`), the band between ignored. A query and a
//! database image are judged by the query's hard and soft positive lists (for sequences,
//! a soft positive is any frame pair within the distance); two queries or two database
//! images by their (centre frames') positions. Images drawn for two places of one batch can
//! be positives of each other: a label follows the distance, not the place an image was
//! drawn for.

use super::mining::MiningSet;
use super::pairs::{Pair, PairLabels};
use super::units::SplitMaps;
use crate::dataset::GeoTag;
use crate::rng::Rng;

/// An image (or unit) of a batch: a kept query or a database image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Item {
    /// A kept query (index into the mining set).
    Query(usize),
    /// A database image.
    Db(usize),
}

/// One place of a batch.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Place {
    /// The kept query.
    pub query: usize,
    /// Its hard positives drawn with it.
    pub database: Vec<usize>,
}

/// The places of `queries` (kept-query indices), each with up to `k − 1` hard positives.
pub fn draw_places(set: &MiningSet, queries: &[usize], k: usize, rng: &mut Rng) -> Vec<Place> {
    queries
        .iter()
        .map(|&q| {
            let hard = &set.hard[q];
            let picked = rng.sample_indices(hard.len(), k.saturating_sub(1).min(hard.len()));
            Place {
                query: q,
                database: picked.into_iter().map(|i| hard[i]).collect(),
            }
        })
        .collect()
}

/// The images of `places`, sorted, each once.
pub fn items_of(places: &[Place]) -> Vec<Item> {
    let mut items: Vec<Item> = places
        .iter()
        .flat_map(|p| {
            std::iter::once(Item::Query(p.query)).chain(p.database.iter().map(|&d| Item::Db(d)))
        })
        .collect();
    items.sort_unstable();
    items.dedup();
    items
}

/// Where unit `units[u]` of `records` was taken (its centre frame).
fn centre<'a>(records: &'a [crate::dataset::ImageRecord], unit: &[usize]) -> &'a GeoTag {
    &records[unit[unit.len() / 2]].tag
}

/// The pairs of `items` (as the module says).
pub fn pair_labels(items: &[Item], set: &MiningSet, train: &SplitMaps) -> PairLabels {
    let at = |it: Item| match it {
        Item::Query(q) => centre(&train.q_records, &train.q_units[set.query_ids[q]]),
        Item::Db(d) => centre(&train.db_records, &train.db_units[d]),
    };
    let by_distance = |a: Item, b: Item| {
        let d = at(a).distance(at(b));
        match d {
            d if d <= set.hard_dist => Pair::Positive,
            d if d > set.soft_dist => Pair::Negative,
            _ => Pair::Ignored,
        }
    };
    PairLabels::new(items.len(), |i, j| match (items[i], items[j]) {
        (Item::Query(q), Item::Db(d)) | (Item::Db(d), Item::Query(q)) => {
            if set.hard[q].contains(&d) {
                Pair::Positive
            } else if set.soft[q].binary_search(&d).is_err() {
                Pair::Negative
            } else {
                Pair::Ignored
            }
        }
        (a, b) => by_distance(a, b),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::ImageRecord;
    use crate::train::cache::MapCache;

    fn record(east: f64) -> ImageRecord {
        let name = format!("@{east}@0@.jpg");
        ImageRecord {
            path: name.clone().into(),
            tag: GeoTag::parse_file_name(&name).unwrap(),
        }
    }

    #[test]
    fn pairs_follow_the_thresholds_and_places_draw_hard_positives() {
        // Database at 0, 5, 18, 60 m; queries at 1 and 58 m; hard 10 m, soft 25 m.
        let db: Vec<ImageRecord> = [0.0, 5.0, 18.0, 60.0].map(record).to_vec();
        let q: Vec<ImageRecord> = [1.0, 58.0].map(record).to_vec();
        let set = MiningSet::new(&db, &q, 10.0, 25.0).unwrap();
        let empty = MapCache::default;
        let train = SplitMaps::images(db, empty(), q, empty(), 25.0);
        let places = draw_places(&set, &[0, 1], 4, &mut Rng::new(1));
        assert_eq!(
            places[0].database,
            vec![0, 1],
            "every hard positive of query 0"
        );
        assert_eq!(places[1].database, vec![3]);
        let items = items_of(&places);
        assert_eq!(
            items,
            [
                Item::Query(0),
                Item::Query(1),
                Item::Db(0),
                Item::Db(1),
                Item::Db(3)
            ]
        );
        let l = pair_labels(&items, &set, &train);
        use Pair::*;
        assert_eq!(l.get(0, 0), Ignored);
        assert_eq!(
            (l.get(0, 2), l.get(2, 0), l.get(0, 3)),
            (Positive, Positive, Positive)
        );
        assert_eq!(
            (l.get(0, 1), l.get(0, 4), l.get(1, 4)),
            (Negative, Negative, Positive)
        );
        assert_eq!((l.get(2, 3), l.get(2, 4)), (Positive, Negative));
        // 18 m from query 0 is between the thresholds: ignored.
        let l = pair_labels(&[Item::Query(0), Item::Db(2)], &set, &train);
        assert_eq!(l.get(0, 1), Ignored);
        // K = 2: one hard positive each.
        let p = draw_places(&set, &[0], 2, &mut Rng::new(3));
        assert_eq!(p[0].database.len(), 1);
    }
}
