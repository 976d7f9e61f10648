//! What a training step minimises ([`Objective`]) and what it gives back ([`StepLoss`]):
//! plain data shared by the engine and by the build without it (`engine/absent.rs`).

use super::pairs::{MultiSimilarity, PairLabels};

/// A (query, positive, negative) triplet as positions in a batch of maps.
pub type TripletSlots = [usize; 3];

/// What a step minimises over the units of its maps.
pub enum Objective<'a> {
    /// The triplet margin loss over `triplets`, summed and divided by `count`.
    Triplet {
        /// (query, positive, negative) unit slots.
        triplets: &'a [TripletSlots],
        /// The margin.
        margin: f32,
        /// The divisor (the triplets of a full batch).
        count: usize,
    },
    /// The multi-similarity loss over the units' pairs, after its miner.
    MultiSimilarity {
        /// Each pair of units: positive, negative or ignored.
        labels: &'a PairLabels,
        /// The loss's and miner's settings.
        ms: MultiSimilarity,
    },
}

/// One step's loss, gradient and (multi-similarity) mined pairs.
pub struct StepLoss {
    /// The loss.
    pub loss: f64,
    /// Its gradient in the net's layout (`Net::layout`).
    pub grad: Vec<f32>,
    /// Pairs the miner kept (positive, negative); none for triplets.
    pub pairs: (usize, usize),
}
