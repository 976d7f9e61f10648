//! Backbone fine-tuning's cut: an ONNX model split at a node into the frozen prefix (run
//! once per image by tract or onnxruntime, its outputs cached) and the trainable tail (run
//! by the engine), and the fine-tuned model written back as the same graph with the tail's
//! trained initializers.
//!
//! Batch norm: the zoo folds it into the convolutions when it builds a model, so a tail
//! trains the folded weights and its statistics stay those of ImageNet (PyTorch's
//! `model.eval()` statistics, not `model.train()`'s batch statistics: batches here are a few
//! correlated triplets, and frozen statistics keep the exported graph identical). An
//! explicit `BatchNormalization` node trains its scale and bias, its mean and variance fixed.

mod attrs;
#[cfg(feature = "train")]
pub mod graph;
#[cfg(feature = "train")]
mod kernels;
mod parse;

use anyhow::{ensure, Context, Result};
use serde::{Deserialize, Serialize};
use tract_onnx::pb::{ModelProto, TensorProto, ValueInfoProto};

use crate::trainable::Layout;

pub use attrs::floats;

/// How a convolution or pool pads.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub enum Pads {
    /// Top, left, bottom, right.
    Explicit([usize; 4]),
    /// `auto_pad` SAME_UPPER (extra padding at the end) or SAME_LOWER.
    Same {
        /// SAME_UPPER.
        upper: bool,
    },
}

/// An operator of a tail, with its parameters as indices into [`Tail::params`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Op {
    /// 2-D convolution (dilation 1).
    Conv {
        /// Weight parameter.
        weight: usize,
        /// Bias parameter.
        bias: Option<usize>,
        /// Kernel height and width.
        kernel: [usize; 2],
        /// Stride.
        stride: usize,
        /// Padding.
        pads: Pads,
        /// Groups.
        group: usize,
    },
    /// `max(x, 0)`.
    Relu,
    /// `min(max(x, lo), hi)` (ReLU6 is 0..6).
    Clip {
        /// Lower bound.
        lo: f32,
        /// Upper bound.
        hi: f32,
    },
    /// Element-wise sum of two values.
    Add,
    /// Inference-mode batch norm: `(x − mean) / sqrt(var + eps) · scale + bias`.
    BatchNorm {
        /// Scale parameter (trained).
        scale: usize,
        /// Bias parameter (trained).
        bias: usize,
        /// Running mean (fixed).
        mean: Vec<f32>,
        /// Running variance (fixed).
        var: Vec<f32>,
        /// ε.
        eps: f32,
    },
    /// Max pooling (square kernel).
    MaxPool {
        /// Kernel side.
        kernel: usize,
        /// Stride.
        stride: usize,
        /// Padding.
        pads: Pads,
    },
}

/// A tail node: its operator and the value slots it reads (slot 0 is the cut tensor; node
/// `i` writes slot `i + 1`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Node {
    /// The ONNX node name.
    pub name: String,
    /// The operator.
    pub op: Op,
    /// Input slots.
    pub inputs: Vec<usize>,
}

/// A trainable initializer of the tail.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Param {
    /// Its initializer name in the ONNX graph.
    pub name: String,
    /// Its shape.
    pub shape: Vec<usize>,
    /// Its values in the model as loaded.
    pub init: Vec<f32>,
}

/// The trainable tail of a backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tail {
    /// The node the cut is at (the tail's first node).
    pub from: String,
    /// The cut tensor (the prefix's output, the tail's input).
    pub input: String,
    /// Nodes in execution order; the last one's output is the model's.
    pub nodes: Vec<Node>,
    /// Trainable parameters, in the layout of the optimiser's vector.
    pub params: Vec<Param>,
}

impl Tail {
    /// The parameters' initial values as one vector.
    pub fn initial(&self) -> Vec<f32> {
        self.params
            .iter()
            .flat_map(|p| p.init.iter().copied())
            .collect()
    }

    /// The number of trainable values.
    pub fn len(&self) -> usize {
        self.params.iter().map(|p| p.init.len()).sum()
    }

    /// `values` (laid out as [`initial`](Self::initial)) cut into each parameter's slice.
    pub fn split_values<'v>(&self, values: &'v [f32]) -> Result<Vec<(&Param, &'v [f32])>> {
        ensure!(
            values.len() == self.len(),
            "{} values for a tail of {}",
            values.len(),
            self.len()
        );
        let mut rest = values;
        Ok(self
            .params
            .iter()
            .map(|p| {
                let (now, later) = rest.split_at(p.init.len());
                rest = later;
                (p, now)
            })
            .collect())
    }

    /// Whether it has no trainable values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Its parameters' names (the ONNX initializers') and shapes: how a vector of its
    /// values ([`initial`](Self::initial), a training state's) is laid out.
    pub fn layout(&self) -> Layout {
        let mut out = Layout::default();
        for p in &self.params {
            out.push(&p.name, &p.shape);
        }
        out
    }
}

/// `model` up to node `at` (exclusive), its output the cut tensor `cut`, keeping only the
/// initializers its nodes read.
fn prefix_model(model: &ModelProto, at: usize, cut: &str) -> ModelProto {
    let mut prefix = model.clone();
    let g = prefix.graph.as_mut().expect("a graph");
    g.node.truncate(at);
    g.output = vec![ValueInfoProto {
        name: cut.to_string(),
        ..g.output[0].clone()
    }];
    if let Some(t) = g.output[0].r#type.as_mut() {
        // The cut tensor's shape is not stated; the runtime infers it from the input.
        if let Some(tract_onnx::pb::type_proto::Value::TensorType(tt)) = t.value.as_mut() {
            tt.shape = None;
        }
    }
    let used: std::collections::HashSet<&str> = g
        .node
        .iter()
        .flat_map(|n| n.input.iter().map(String::as_str))
        .collect();
    let keep: Vec<TensorProto> = g
        .initializer
        .iter()
        .filter(|t| used.contains(t.name.as_str()))
        .cloned()
        .collect();
    g.initializer = keep;
    prefix
}

/// Splits `model` at node `from`: the prefix (a model whose output is `from`'s data input)
/// and the tail from `from` to the graph's output.
pub fn split(model: &ModelProto, from: &str) -> Result<(ModelProto, Tail)> {
    let graph = model
        .graph
        .as_ref()
        .context("the ONNX model has no graph")?;
    let at = graph.node.iter().position(|n| n.name == from).with_context(|| {
        let convs: Vec<&str> = graph
            .node
            .iter()
            .filter(|n| n.op_type == "Conv")
            .map(|n| n.name.as_str())
            .collect();
        let tail: Vec<&str> = convs.iter().rev().take(6).rev().copied().collect();
        format!("--train-from: the model has no node named {from:?} (its last Conv nodes: {tail:?})")
    })?;
    ensure!(
        graph.output.len() == 1,
        "the model has {} outputs; a trainable tail needs one",
        graph.output.len()
    );
    let cut = graph.node[at]
        .input
        .first()
        .cloned()
        .context("the cut node has no input")?;
    let mut reader = parse::Reader::new(graph, &cut);
    let mut nodes = Vec::new();
    for (i, n) in graph.node[at..].iter().enumerate() {
        let (op, inputs) = reader.node(n, from)?;
        ensure!(
            n.output.len() == 1,
            "tail node {} has {} outputs",
            n.name,
            n.output.len()
        );
        reader.wrote(&n.output[0], i + 1);
        nodes.push(Node {
            name: n.name.clone(),
            op,
            inputs,
        });
    }
    let out = &graph.output[0].name;
    ensure!(
        reader.slot_of(out) == Some(nodes.len()),
        "the model's output {out} is not the tail's last node"
    );
    let prefix = prefix_model(model, at, &cut);
    let params = reader.params();
    Ok((
        prefix,
        Tail {
            from: from.into(),
            input: cut,
            nodes,
            params,
        },
    ))
}

/// `model` with the tail's initializers replaced by `values` (laid out as
/// [`Tail::initial`]).
pub fn export(model: &ModelProto, tail: &Tail, values: &[f32]) -> Result<ModelProto> {
    let parts = tail.split_values(values)?;
    let mut out = model.clone();
    let g = out.graph.as_mut().context("the ONNX model has no graph")?;
    for (p, now) in parts {
        let t = g
            .initializer
            .iter_mut()
            .find(|t| t.name == p.name)
            .with_context(|| format!("the model has no initializer {}", p.name))?;
        t.float_data.clear();
        t.raw_data = now.iter().flat_map(|v| v.to_le_bytes()).collect();
    }
    Ok(out)
}

#[cfg(all(test, feature = "train"))]
mod graph_tests;
