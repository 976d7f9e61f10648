//! Reading a tail's nodes from the ONNX graph: each node's operator, its trainable
//! initializers (collected once each, in the order first read) and the value slots it reads.

use anyhow::{bail, ensure, Context, Result};
use std::collections::HashMap;
use tract_onnx::pb::{GraphProto, NodeProto, TensorProto};

use super::attrs::{float, floats, int, ints, pads};
use super::{Op, Pads, Param};

/// What the nodes read so far have made: the value slots by tensor name (slot 0 is the cut
/// tensor) and the trainable parameters.
pub(super) struct Reader<'g> {
    inits: HashMap<&'g str, &'g TensorProto>,
    slots: HashMap<String, usize>,
    params: Vec<Param>,
    param_of: HashMap<String, usize>,
}

impl<'g> Reader<'g> {
    /// A reader of `graph`'s nodes after the cut at tensor `cut`.
    pub(super) fn new(graph: &'g GraphProto, cut: &str) -> Self {
        Reader {
            inits: graph
                .initializer
                .iter()
                .map(|t| (t.name.as_str(), t))
                .collect(),
            slots: HashMap::from([(cut.to_string(), 0)]),
            params: Vec::new(),
            param_of: HashMap::new(),
        }
    }

    /// Records that tensor `name` is slot `slot`'s value.
    pub(super) fn wrote(&mut self, name: &str, slot: usize) {
        self.slots.insert(name.to_string(), slot);
    }

    /// The slot holding tensor `name`, if a tail node wrote it.
    pub(super) fn slot_of(&self, name: &str) -> Option<usize> {
        self.slots.get(name).copied()
    }

    /// The trainable parameters read.
    pub(super) fn params(self) -> Vec<Param> {
        self.params
    }

    /// The parameter index of initializer `name`, read by node `n`.
    fn param(&mut self, n: &NodeProto, name: &str) -> Result<usize> {
        if let Some(&p) = self.param_of.get(name) {
            return Ok(p);
        }
        let t = self.inits.get(name).with_context(|| {
            format!(
                "tail node {}: its weight {name} is not an initializer",
                n.name
            )
        })?;
        self.params.push(Param {
            name: name.into(),
            shape: t.dims.iter().map(|&d| d as usize).collect(),
            init: floats(t)?,
        });
        self.param_of.insert(name.into(), self.params.len() - 1);
        Ok(self.params.len() - 1)
    }

    /// The slot of tensor `x`, read by node `n`.
    fn slot(&self, n: &NodeProto, x: &str) -> Result<usize> {
        self.slot_of(x).with_context(|| {
            format!(
                "tail node {} reads {x}, which the prefix computes: cut at a node that \
                 starts a branch-free stretch (e.g. the first layer of a stage)",
                n.name
            )
        })
    }

    /// The constant initializer `name`'s values.
    fn constant(&self, n: &NodeProto, name: &str) -> Result<Vec<f32>> {
        let t = self.inits.get(name).with_context(|| {
            format!("tail node {}: {name} is not a constant initializer", n.name)
        })?;
        floats(t)
    }

    /// Node `n`'s operator and the slots it reads (`from`: the cut, for messages).
    pub(super) fn node(&mut self, n: &NodeProto, from: &str) -> Result<(Op, Vec<usize>)> {
        let data: Vec<&String> = n.input.iter().filter(|x| !x.is_empty()).collect();
        let first = || -> Result<usize> {
            let x = data.first().context("a node without input")?;
            self.slot(n, x)
        };
        Ok(match n.op_type.as_str() {
            "Conv" => {
                let x = first()?;
                (self.conv(n, &data)?, vec![x])
            }
            "Relu" => (Op::Relu, vec![first()?]),
            "Clip" => {
                let bound = |k: usize, default: f32| -> Result<f32> {
                    match data.get(k) {
                        Some(name) => (self.constant(n, name)?.first().copied())
                            .context("an empty Clip bound"),
                        None => Ok(default),
                    }
                };
                let (lo, hi) = match (float(n, "min"), float(n, "max")) {
                    (Some(lo), Some(hi)) => (lo, hi),
                    _ => (bound(1, f32::NEG_INFINITY)?, bound(2, f32::INFINITY)?),
                };
                (Op::Clip { lo, hi }, vec![first()?])
            }
            "Add" => {
                let y = data.get(1).context("Add with one input")?;
                (Op::Add, vec![first()?, self.slot(n, y)?])
            }
            "BatchNormalization" => {
                let x = first()?;
                (self.batch_norm(n, &data)?, vec![x])
            }
            "MaxPool" => (max_pool(n)?, vec![first()?]),
            other => bail!(
                "the tail from {from} holds node {} of type {other}, which the training \
                 engine cannot train (it trains Conv, Relu, Clip, Add, BatchNormalization, \
                 MaxPool): cut later",
                n.name
            ),
        })
    }

    fn conv(&mut self, n: &NodeProto, data: &[&String]) -> Result<Op> {
        ensure!(
            ints(n, "dilations").is_none_or(|d| d.iter().all(|&v| v == 1)),
            "tail node {}: dilated convolutions cannot be trained",
            n.name
        );
        let strides = ints(n, "strides").unwrap_or_else(|| vec![1, 1]);
        ensure!(
            strides.len() == 2 && strides[0] == strides[1],
            "tail node {}: strides {strides:?} are not square",
            n.name
        );
        let weight = self.param(n, data.get(1).context("Conv without weight")?)?;
        let bias = data.get(2).map(|b| self.param(n, b)).transpose()?;
        let shape = &self.params[weight].shape;
        ensure!(shape.len() == 4, "tail node {}: weight is not 4-D", n.name);
        Ok(Op::Conv {
            weight,
            bias,
            kernel: [shape[2], shape[3]],
            stride: strides[0] as usize,
            pads: pads(n)?,
            group: int(n, "group").unwrap_or(1).max(1) as usize,
        })
    }

    fn batch_norm(&mut self, n: &NodeProto, data: &[&String]) -> Result<Op> {
        let fixed = |k: usize| -> Result<Vec<f32>> {
            let name = data
                .get(k)
                .context("BatchNormalization without statistics")?;
            floats(
                self.inits
                    .get(name.as_str())
                    .context("statistics not initializers")?,
            )
        };
        let (mean, var) = (fixed(3)?, fixed(4)?);
        Ok(Op::BatchNorm {
            scale: self.param(n, data.get(1).context("BatchNormalization without scale")?)?,
            bias: self.param(n, data.get(2).context("BatchNormalization without bias")?)?,
            mean,
            var,
            eps: float(n, "epsilon").unwrap_or(1e-5),
        })
    }
}

/// A square max pool whose stride is its kernel, unpadded: what the engine trains.
fn max_pool(n: &NodeProto) -> Result<Op> {
    let k = ints(n, "kernel_shape").unwrap_or_default();
    let s = ints(n, "strides").unwrap_or_else(|| k.clone());
    ensure!(
        k.len() == 2 && k[0] == k[1] && s.len() == 2 && s[0] == s[1],
        "tail node {}: only square max pools can be trained",
        n.name
    );
    // The engine's pool is a maximum over whole, separate windows.
    let pads = pads(n)?;
    let padded = pads != Pads::Explicit([0; 4]);
    ensure!(
        k[0] == s[0] && !padded,
        "tail node {}: a max pool of kernel {} at stride {}{} cannot be trained (the engine \
         trains unpadded pools whose stride is their kernel): cut later",
        n.name,
        k[0],
        s[0],
        if padded { ", padded" } else { "" }
    );
    Ok(Op::MaxPool {
        kernel: k[0] as usize,
        stride: s[0] as usize,
        pads,
    })
}
