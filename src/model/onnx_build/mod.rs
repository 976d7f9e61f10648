//! A small ONNX graph builder (opset 13) on top of the protobuf types of `tract_onnx::pb`.
//!
//! It emits exactly what the built-in backbones need: float initializers, `Conv` (explicit
//! pads or `auto_pad`, strides, groups), batch norm folded into the convolution at build
//! time (or kept as a `BatchNormalization` node), `Relu`, ReLU6 as an opset-13 `Clip` with
//! `min`/`max` inputs, `Add`, `MaxPool`, `GlobalAveragePool`, `Flatten` and `Gemm`; and the
//! transformer blocks of [`transformer`] (layer norm, GELU, attention, SeqPool, clip inputs).
//!
//! ```no_run
//! use vgloc::model::onnx_build::{Builder, Conv2d, ConvSpec, InputShape};
//! let mut b = Builder::new("demo", InputShape::nchw(None, 3, Some(32), Some(32)));
//! let x = b.input_name();
//! let conv = Conv2d::zeros(8, 3, 3, 3, 1);
//! let y = b.conv("c1", &x, &conv, &ConvSpec::same(3, 2));
//! let y = b.relu(&y);
//! b.output(&y, Some(8));
//! b.save("demo.onnx").unwrap();
//! ```

mod attrs;
mod layers;
pub mod transformer;

pub use attrs::{attr_float, attr_int, attr_ints, attr_string};
pub use layers::{BatchNorm, Conv2d, ConvSpec, InputShape, Padding};
pub use transformer::{AttentionRef, LayerNormRef, LinearRef};

use attrs::{dim, pad_attrs, value_info};

use anyhow::{Context, Result};
use prost::Message;
use std::path::Path;
use tract_onnx::pb::{
    tensor_proto::DataType, tensor_shape_proto::Dimension, AttributeProto, GraphProto, ModelProto,
    NodeProto, OperatorSetIdProto, TensorProto,
};

/// ONNX operator set the builder targets.
pub const OPSET: i64 = 13;
/// Name of the graph input.
pub const INPUT_NAME: &str = "input";
/// Name of the graph output.
pub const OUTPUT_NAME: &str = "output";

/// Builds one graph: a single `input`, a chain of nodes, a single `output`.
#[derive(Debug, Clone)]
pub struct Builder {
    graph: GraphProto,
    input: InputShape,
    counter: usize,
    relu6_bounds: bool,
}

impl Builder {
    /// A new graph named `name` with one float input of shape `input`.
    pub fn new(name: &str, input: InputShape) -> Self {
        let dims = vec![
            dim(input.batch, "N"),
            dim(Some(input.channels), "C"),
            dim(input.height, "H"),
            dim(input.width, "W"),
        ];
        let graph = GraphProto {
            name: name.into(),
            input: vec![value_info(INPUT_NAME, dims)],
            ..Default::default()
        };
        Builder {
            graph,
            input,
            counter: 0,
            relu6_bounds: false,
        }
    }

    /// Name of the graph input value.
    pub fn input_name(&self) -> String {
        INPUT_NAME.to_string()
    }

    /// The declared input shape.
    pub fn input_shape(&self) -> InputShape {
        self.input
    }

    /// Number of nodes added so far.
    pub fn node_count(&self) -> usize {
        self.graph.node.len()
    }

    /// Adds a float initializer `name` with `dims` and returns its name.
    pub fn initializer(&mut self, name: &str, dims: &[usize], data: Vec<f32>) -> String {
        debug_assert_eq!(
            dims.iter().product::<usize>(),
            data.len(),
            "initializer {name}"
        );
        let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.graph.initializer.push(TensorProto {
            name: name.into(),
            dims: dims.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Float as i32,
            raw_data: raw,
            ..Default::default()
        });
        name.to_string()
    }

    /// Adds a node `op` reading `inputs` and returns the name of its single output
    /// (derived from `label`, made unique).
    pub fn node(
        &mut self,
        op: &str,
        label: &str,
        inputs: &[&str],
        attribute: Vec<AttributeProto>,
    ) -> String {
        self.counter += 1;
        let name = format!("{label}_{}", self.counter);
        self.graph.node.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![name.clone()],
            name: name.clone(),
            op_type: op.into(),
            attribute,
            ..Default::default()
        });
        name
    }

    /// A convolution layer `label` (its initializers are `label.weight` / `label.bias`).
    pub fn conv(&mut self, label: &str, x: &str, conv: &Conv2d, spec: &ConvSpec) -> String {
        debug_assert_eq!(
            (conv.kh, conv.kw),
            (spec.kernel, spec.kernel),
            "conv {label}"
        );
        let shape = [conv.out_channels, conv.in_per_group, conv.kh, conv.kw];
        let w = self.initializer(&format!("{label}.weight"), &shape, conv.weight.clone());
        let mut inputs = vec![x.to_string(), w];
        if let Some(b) = &conv.bias {
            inputs.push(self.initializer(
                &format!("{label}.bias"),
                &[conv.out_channels],
                b.clone(),
            ));
        }
        let s = spec.stride as i64;
        let mut attrs = vec![
            attr_ints("kernel_shape", &[conv.kh as i64, conv.kw as i64]),
            attr_ints("strides", &[s, s]),
            attr_ints("dilations", &[1, 1]),
            attr_int("group", spec.group as i64),
        ];
        pad_attrs(spec.padding, &mut attrs);
        let refs: Vec<&str> = inputs.iter().map(String::as_str).collect();
        self.node("Conv", label, &refs, attrs)
    }

    /// A convolution followed by a batch norm folded into it.
    pub fn conv_bn(
        &mut self,
        label: &str,
        x: &str,
        conv: &Conv2d,
        bn: &BatchNorm,
        spec: &ConvSpec,
    ) -> Result<String> {
        let mut folded = conv.clone();
        folded
            .fold_bn(bn)
            .with_context(|| format!("layer {label}"))?;
        Ok(self.conv(label, x, &folded, spec))
    }

    /// An explicit `BatchNormalization` node (for graphs that keep batch norm unfolded).
    pub fn batch_norm(&mut self, label: &str, x: &str, bn: &BatchNorm) -> String {
        let c = bn.gamma.len();
        let names: Vec<String> = [
            ("scale", &bn.gamma),
            ("B", &bn.beta),
            ("mean", &bn.mean),
            ("var", &bn.var),
        ]
        .into_iter()
        .map(|(n, v)| self.initializer(&format!("{label}.{n}"), &[c], v.clone()))
        .collect();
        let mut inputs = vec![x];
        inputs.extend(names.iter().map(String::as_str));
        self.node(
            "BatchNormalization",
            label,
            &inputs,
            vec![attr_float("epsilon", bn.eps)],
        )
    }

    /// `max(x, 0)`.
    pub fn relu(&mut self, x: &str) -> String {
        self.node("Relu", "relu", &[x], vec![])
    }

    /// `min(max(x, 0), 6)` as an opset-13 `Clip` with scalar `min` / `max` inputs.
    pub fn relu6(&mut self, x: &str) -> String {
        if !self.relu6_bounds {
            self.initializer("relu6.min", &[], vec![0.0]);
            self.initializer("relu6.max", &[], vec![6.0]);
            self.relu6_bounds = true;
        }
        self.node("Clip", "relu6", &[x, "relu6.min", "relu6.max"], vec![])
    }

    /// Element-wise `a + b`.
    pub fn add(&mut self, a: &str, b: &str) -> String {
        self.node("Add", "add", &[a, b], vec![])
    }

    /// Max pooling with a square window.
    pub fn max_pool(&mut self, x: &str, kernel: usize, stride: usize, padding: Padding) -> String {
        let (k, s) = (kernel as i64, stride as i64);
        let mut attrs = vec![
            attr_ints("kernel_shape", &[k, k]),
            attr_ints("strides", &[s, s]),
        ];
        pad_attrs(padding, &mut attrs);
        self.node("MaxPool", "maxpool", &[x], attrs)
    }

    /// Global average pooling: `N×C×H×W → N×C×1×1`.
    pub fn global_avg_pool(&mut self, x: &str) -> String {
        self.node("GlobalAveragePool", "gap", &[x], vec![])
    }

    /// `N×C×1×1 → N×C`.
    pub fn flatten(&mut self, x: &str) -> String {
        self.node("Flatten", "flatten", &[x], vec![attr_int("axis", 1)])
    }

    /// A fully connected layer `label`: `y = x · Wᵀ + b`, `weight` `[out, in]` (PyTorch `Linear`).
    pub fn linear(
        &mut self,
        label: &str,
        x: &str,
        weight: Vec<f32>,
        bias: Vec<f32>,
        shape: [usize; 2],
    ) -> String {
        let w = self.initializer(&format!("{label}.weight"), &shape, weight);
        let b = self.initializer(&format!("{label}.bias"), &[shape[0]], bias);
        self.node("Gemm", label, &[x, &w, &b], vec![attr_int("transB", 1)])
    }

    /// Declares `x` as the graph output `output`, rank 4 (`N×C×h×w`, `channels` if known) or,
    /// for [`Self::output_2d`], rank 2.
    pub fn output(&mut self, x: &str, channels: Option<usize>) {
        let dims = vec![
            dim(self.input.batch, "N"),
            dim(channels, "C_out"),
            dim(None, "H_out"),
            dim(None, "W_out"),
        ];
        self.finish_output(x, dims);
    }

    /// Declares `x` as a rank-2 output `N×D`.
    pub fn output_2d(&mut self, x: &str, dims_out: Option<usize>) {
        let dims = vec![dim(self.input.batch, "N"), dim(dims_out, "D")];
        self.finish_output(x, dims);
    }

    fn finish_output(&mut self, x: &str, dims: Vec<Dimension>) {
        // Rename the producing node's output so that the graph output is always `output`.
        for n in &mut self.graph.node {
            for o in &mut n.output {
                if o == x {
                    *o = OUTPUT_NAME.into();
                }
            }
            for i in &mut n.input {
                if i == x {
                    *i = OUTPUT_NAME.into();
                }
            }
        }
        self.graph.output = vec![value_info(OUTPUT_NAME, dims)];
    }

    /// Number of float parameters in the initializers so far.
    pub fn param_count(&self) -> usize {
        self.graph
            .initializer
            .iter()
            .map(|t| t.raw_data.len() / 4)
            .sum()
    }

    /// The finished model (IR version 7, opset 13).
    pub fn finish(self) -> ModelProto {
        ModelProto {
            ir_version: 7,
            opset_import: vec![OperatorSetIdProto {
                domain: String::new(),
                version: OPSET,
            }],
            producer_name: "vgloc".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            graph: Some(self.graph),
            ..Default::default()
        }
    }

    /// Finishes the model and writes it to `path`.
    pub fn save(self, path: impl AsRef<Path>) -> Result<()> {
        save_model(&self.finish(), path.as_ref())
    }
}

/// Writes `model` as a binary ONNX file, creating the parent folder if needed.
pub fn save_model(model: &ModelProto, path: &Path) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(path, model.encode_to_vec())
        .with_context(|| format!("writing {}", path.display()))
}

/// Reads a binary ONNX file into its protobuf form.
pub fn load_model(path: &Path) -> Result<ModelProto> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    ModelProto::decode(bytes.as_slice())
        .with_context(|| format!("{} is not an ONNX model", path.display()))
}

#[cfg(test)]
mod tests;
