//! What every trainable layer shares, whichever stage it belongs to (a head in
//! [`crate::aggregate`], a sequence layer in [`crate::sequence::layers`], a backbone tail in
//! [`crate::train::backbone_cut`]): its parameters by name and shape ([`Param`]), the
//! [`Layout`] that places several layers' parameters in one flat vector (the optimiser's
//! moments, the resume file, the engine's gradient), and the [`Layer`] trait that puts a
//! layer's service forward and its training graph side by side. With the `train` feature,
//! [`graph`] holds the named variables a graph reads and the small differentiable operations
//! graphs are made of.

#[cfg(test)]
pub mod checks;
#[cfg(feature = "train")]
pub mod graph;
pub mod layout;

use anyhow::{ensure, Result};

pub use layout::{Layout, Slot};

/// Floor on a norm before dividing, as `torch.nn.functional.normalize` does.
pub const NORM_EPS: f32 = 1e-12;

/// nn.LayerNorm's default ε.
pub const LAYER_NORM_EPS: f32 = 1e-5;

/// One parameter tensor of a layer.
#[derive(Debug, Clone, PartialEq)]
pub struct Param<'a> {
    /// Its name in the layer (PyTorch's state-dict name where the layer has a PyTorch
    /// original), unique within the layer.
    pub name: String,
    /// Its shape (the values are row-major).
    pub shape: Vec<usize>,
    /// Its values.
    pub values: &'a [f32],
}

impl<'a> Param<'a> {
    /// A parameter named `name` of `shape` holding `values`.
    pub fn new(name: impl Into<String>, shape: &[usize], values: &'a [f32]) -> Self {
        Param {
            name: name.into(),
            shape: shape.to_vec(),
            values,
        }
    }
}

/// A batch as plain values: row-major data of a shape (what [`Layer::forward_batch`] takes
/// and gives, so that one test harness drives every layer).
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    /// The shape, batch first.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

impl Array {
    /// `data` of `shape`; refuses a length that is not the shape's.
    pub fn new(shape: &[usize], data: Vec<f32>) -> Result<Array> {
        let n: usize = shape.iter().product();
        ensure!(
            data.len() == n,
            "{} values for a {shape:?} array of {n}",
            data.len()
        );
        Ok(Array {
            shape: shape.to_vec(),
            data,
        })
    }
}

/// A trainable layer: its parameters by name, the service's forward code, and (with the
/// `train` feature) the same computation as a graph over variables looked up by name. The
/// engine trains the graph; the service runs the forward; tests check the two agree and the
/// graph's gradient against finite differences of the forward, for every variant of every
/// layer enum.
pub trait Layer {
    /// A short label for messages and reports (`netvlad(k=64)`).
    fn label(&self) -> String;

    /// Its parameters, in a fixed order (none: nothing to train).
    fn params(&self) -> Vec<Param<'_>> {
        Vec::new()
    }

    /// The same parameters' values, mutably, in [`params`](Self::params)' order.
    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        Vec::new()
    }

    /// The service's forward over a batch (heads: B×C×H×W maps → B×D descriptors; sequence
    /// layers: B×F×D frame descriptors → B×out; non-local blocks: B×F×C×H×W maps → the
    /// same).
    fn forward_batch(&self, x: &Array) -> Result<Array>;

    /// The same computation as a candle graph over `vars` (this layer's parameters by their
    /// names) for `x` of [`forward_batch`](Self::forward_batch)'s shape.
    /// A layer without parameters has no graph: it is not trained.
    #[cfg(feature = "train")]
    fn graph(&self, vars: &graph::Vars, x: &candle_core::Tensor) -> Result<candle_core::Tensor> {
        let _ = (vars, x);
        anyhow::bail!("{} has no parameters to train", self.label())
    }

    /// Its parameters' names and shapes.
    fn layout(&self) -> Layout {
        Layout::of(&self.params())
    }

    /// Its parameters as one vector, in [`params`](Self::params)' order.
    fn flat_params(&self) -> Vec<f32> {
        self.params()
            .iter()
            .flat_map(|p| p.values.iter().copied())
            .collect()
    }

    /// Sets every parameter from `tensors` (name, shape, row-major values; a checkpoint's
    /// state dict after its names are mapped to the layer's), as PyTorch's
    /// `load_state_dict(strict=True)`: a parameter missing from `tensors`, one of another
    /// shape, or a tensor the layer has no parameter for is an error naming it, and the
    /// layer is left unchanged.
    fn load_named(&mut self, tensors: &[(String, Vec<usize>, Vec<f32>)]) -> Result<()> {
        let label = self.label();
        let params = self.params();
        let mut values = Vec::with_capacity(params.iter().map(|p| p.values.len()).sum());
        for p in &params {
            let Some((_, shape, v)) = tensors.iter().find(|(n, _, _)| *n == p.name) else {
                anyhow::bail!(
                    "{label}: the weights have no tensor {} ({:?})",
                    p.name,
                    p.shape
                )
            };
            ensure!(
                *shape == p.shape && v.len() == p.values.len(),
                "{label}: tensor {} is {shape:?} in the weights, {:?} in the head",
                p.name,
                p.shape
            );
            values.extend_from_slice(v);
        }
        if let Some((name, shape, _)) =
            (tensors.iter()).find(|(n, _, _)| !params.iter().any(|p| p.name == *n))
        {
            let names: Vec<&str> = params.iter().map(|p| p.name.as_str()).collect();
            anyhow::bail!("{label}: the weights have a tensor {name} {shape:?} the head does not (it has {names:?})");
        }
        drop(params);
        self.set_flat_params(&values)
    }

    /// Writes `values` (laid out as [`flat_params`](Self::flat_params)) back.
    fn set_flat_params(&mut self, values: &[f32]) -> Result<()> {
        let n: usize = self.params().iter().map(|p| p.values.len()).sum();
        ensure!(
            values.len() == n,
            "{} values for {}, which has {n} parameters",
            values.len(),
            self.label()
        );
        let mut rest = values;
        for part in self.params_mut() {
            let (now, later) = rest.split_at(part.len());
            part.copy_from_slice(now);
            rest = later;
        }
        Ok(())
    }
}
