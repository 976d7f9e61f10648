//! Stands in for the training engine in a build without the `train` feature: training says
//! so instead of running.

use anyhow::{bail, Result};

use crate::model::FeatureMap;
use crate::train::backbone_cut::Tail;
use crate::train::net::Net;
pub use crate::train::objective::{Objective, StepLoss, TripletSlots};

/// Fails as [`available`] does.
pub fn describe_through_tail(_net: Net, _maps: &[FeatureMap]) -> Result<Vec<f32>> {
    available().map(|()| Vec::new())
}

/// Fails: this build has no engine.
pub fn available() -> Result<()> {
    bail!(
        "this vgloc was built without the `train` feature (the autodiff engine): \
         rebuild with default features to train"
    )
}

/// Fails as [`available`] does.
pub fn loss_and_grad(
    _net: Net,
    _maps: &[FeatureMap],
    _triplets: &[TripletSlots],
    _margin: f32,
    _count: usize,
) -> Result<(f64, Vec<f32>)> {
    available().map(|()| (0.0, Vec::new()))
}

/// Fails as [`available`] does.
pub fn run_tail(_tail: &Tail, _values: &[f32], _maps: &[FeatureMap]) -> Result<Vec<FeatureMap>> {
    available().map(|()| Vec::new())
}

/// Fails as [`available`] does.
pub fn objective_and_grad(
    _net: Net,
    _maps: &[FeatureMap],
    _objective: &Objective,
    _dropout_seed: Option<u64>,
) -> Result<StepLoss> {
    available().map(|()| StepLoss {
        loss: 0.0,
        grad: Vec::new(),
        pairs: (0, 0),
    })
}
