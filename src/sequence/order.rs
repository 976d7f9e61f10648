//! The frame order a sequence is described in: as built, reversed, or shuffled (thesis
//! Table 6.11's experiment, on the queries at `eval --order` and on the database at `index
//! --seq-db-order`).

use crate::rng::Rng;

named_enum! {
    /// Frame order of the query sequences at evaluation (of the database sequences at
    /// `index --seq-db-order`).
    #[derive(Default)]
    Reorder("frame order") {
        /// As built.
        #[default]
        Normal = "normal",
        /// Last frame first.
        Reverse = "reverse",
        /// A seeded random permutation per sequence.
        Shuffle = "shuffle",
    }
}

/// The frames of `unit` in the order `order` asks for (`index`: the unit's number, which
/// seeds its shuffle).
pub fn reorder(unit: &[usize], order: Reorder, seed: u64, index: usize) -> Vec<usize> {
    let mut v = unit.to_vec();
    match order {
        Reorder::Normal => {}
        Reorder::Reverse => v.reverse(),
        Reorder::Shuffle => Rng::derive(seed, index as u64).shuffle(&mut v),
    }
    v
}
