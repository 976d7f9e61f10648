//! A small ONNX graph builder (opset 13) on top of the protobuf types of `tract_onnx::pb`.
//!
//! It emits exactly what the built-in backbones need: float initializers, `Conv` (explicit
//! pads or `auto_pad`, strides, groups), batch norm folded into the convolution at build
//! time (or kept as a `BatchNormalization` node), `Relu`, ReLU6 as an opset-13 `Clip` with
//! `min`/`max` inputs, `Add`, `MaxPool`, `GlobalAveragePool`, `Flatten` and `Gemm`.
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

use anyhow::{ensure, Context, Result};
use prost::Message;
use std::path::Path;
use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType,
    tensor_shape_proto::dimension::Value as DimValue, tensor_shape_proto::Dimension, type_proto,
    AttributeProto, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, ValueInfoProto,
};

/// ONNX operator set the builder targets.
pub const OPSET: i64 = 13;
/// Name of the graph input.
pub const INPUT_NAME: &str = "input";
/// Name of the graph output.
pub const OUTPUT_NAME: &str = "output";

/// Shape of the `input` tensor; `None` dimensions are symbolic (`N`, `H`, `W`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputShape {
    /// Batch size, or symbolic `N`.
    pub batch: Option<usize>,
    /// Number of channels (3 for images).
    pub channels: usize,
    /// Height, or symbolic `H`.
    pub height: Option<usize>,
    /// Width, or symbolic `W`.
    pub width: Option<usize>,
}

impl InputShape {
    /// An `N×C×H×W` input.
    pub fn nchw(
        batch: Option<usize>,
        channels: usize,
        height: Option<usize>,
        width: Option<usize>,
    ) -> Self {
        InputShape {
            batch,
            channels,
            height,
            width,
        }
    }
}

/// How a convolution or pooling pads its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// Explicit `[top, left, bottom, right]` pads.
    Explicit([usize; 4]),
    /// TensorFlow "SAME": output = ceil(in / stride), the odd pixel of padding at the end
    /// (ONNX `auto_pad = SAME_UPPER`).
    SameUpper,
    /// No padding.
    Valid,
}

/// Geometry of a 2-D convolution (square kernels and strides, as in every built-in model).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    /// Kernel side.
    pub kernel: usize,
    /// Stride in both directions.
    pub stride: usize,
    /// Padding.
    pub padding: Padding,
    /// Number of groups (the channel count for a depthwise convolution).
    pub group: usize,
}

impl ConvSpec {
    /// Symmetric explicit padding `pad` on every side (PyTorch's `padding=pad`).
    pub fn new(kernel: usize, stride: usize, pad: usize) -> Self {
        ConvSpec {
            kernel,
            stride,
            padding: Padding::Explicit([pad; 4]),
            group: 1,
        }
    }

    /// TensorFlow "SAME" padding.
    pub fn same(kernel: usize, stride: usize) -> Self {
        ConvSpec {
            kernel,
            stride,
            padding: Padding::SameUpper,
            group: 1,
        }
    }

    /// The same geometry with `group` groups.
    pub fn groups(mut self, group: usize) -> Self {
        self.group = group;
        self
    }
}

/// Convolution weights in PyTorch/ONNX layout `[out, in / group, kh, kw]`, with an optional bias.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv2d {
    /// Output channels.
    pub out_channels: usize,
    /// Input channels per group.
    pub in_per_group: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// `out * in_per_group * kh * kw` weights, row-major.
    pub weight: Vec<f32>,
    /// One bias per output channel, if any.
    pub bias: Option<Vec<f32>>,
}

impl Conv2d {
    /// Wraps weights, checking the length against the shape.
    pub fn new(shape: [usize; 4], weight: Vec<f32>, bias: Option<Vec<f32>>) -> Result<Self> {
        let [o, i, kh, kw] = shape;
        ensure!(
            weight.len() == o * i * kh * kw,
            "conv weight has {} values, shape {shape:?} needs {}",
            weight.len(),
            o * i * kh * kw
        );
        if let Some(b) = &bias {
            ensure!(
                b.len() == o,
                "conv bias has {} values, expected {o}",
                b.len()
            );
        }
        Ok(Conv2d {
            out_channels: o,
            in_per_group: i,
            kh,
            kw,
            weight,
            bias,
        })
    }

    /// All-zero weights, no bias; `in_channels` is the full input channel count.
    pub fn zeros(out: usize, in_channels: usize, kh: usize, kw: usize, group: usize) -> Self {
        let i = in_channels / group.max(1);
        Conv2d {
            out_channels: out,
            in_per_group: i,
            kh,
            kw,
            weight: vec![0.0; out * i * kh * kw],
            bias: None,
        }
    }

    /// He (Kaiming) normal initialisation, std = sqrt(2 / fan_in), zero bias; `in_channels` is
    /// the full input channel count.
    pub fn he(
        rng: &mut crate::rng::Rng,
        out: usize,
        in_channels: usize,
        k: usize,
        group: usize,
    ) -> Self {
        let mut c = Conv2d::zeros(out, in_channels, k, k, group);
        let std = (2.0 / (c.in_per_group * k * k) as f32).sqrt();
        c.weight.iter_mut().for_each(|w| *w = rng.normal() * std);
        c
    }

    /// Folds an eval-mode batch norm that follows this convolution into its weights and bias.
    pub fn fold_bn(&mut self, bn: &BatchNorm) -> Result<()> {
        let o = self.out_channels;
        let lens = [bn.gamma.len(), bn.beta.len(), bn.mean.len(), bn.var.len()];
        ensure!(
            o > 0 && !self.weight.is_empty() && lens.iter().all(|&n| n == o),
            "batch norm has {lens:?} values, the convolution before it {o} channels"
        );
        let per = self.weight.len() / o;
        let bias = self.bias.get_or_insert_with(|| vec![0.0; o]);
        let chunks = self.weight.chunks_mut(per).zip(bias.iter_mut());
        for (c, (w, b)) in chunks.enumerate() {
            let scale = bn.gamma[c] / (bn.var[c] + bn.eps).sqrt();
            w.iter_mut().for_each(|w| *w *= scale);
            *b = (*b - bn.mean[c]) * scale + bn.beta[c];
        }
        Ok(())
    }
}

/// Eval-mode batch normalisation parameters: `y = (x - mean) / sqrt(var + eps) * gamma + beta`.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchNorm {
    /// Scale (PyTorch `weight`).
    pub gamma: Vec<f32>,
    /// Shift (PyTorch `bias`).
    pub beta: Vec<f32>,
    /// Running mean.
    pub mean: Vec<f32>,
    /// Running variance.
    pub var: Vec<f32>,
    /// Variance epsilon.
    pub eps: f32,
}

impl BatchNorm {
    /// The identity transform over `c` channels (PyTorch's freshly initialised batch norm).
    pub fn identity(c: usize, eps: f32) -> Self {
        BatchNorm {
            gamma: vec![1.0; c],
            beta: vec![0.0; c],
            mean: vec![0.0; c],
            var: vec![1.0; c],
            eps,
        }
    }
}

/// Builds one graph: a single `input`, a chain of nodes, a single `output`.
#[derive(Debug, Clone)]
pub struct Builder {
    graph: GraphProto,
    input: InputShape,
    counter: usize,
    relu6_bounds: bool,
}

fn attr(name: &str, ty: AttributeType) -> AttributeProto {
    AttributeProto {
        name: name.into(),
        r#type: ty as i32,
        ..Default::default()
    }
}

/// An integer attribute.
pub fn attr_int(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        i: v,
        ..attr(name, AttributeType::Int)
    }
}

/// An integer-list attribute.
pub fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        ints: v.to_vec(),
        ..attr(name, AttributeType::Ints)
    }
}

/// A float attribute.
pub fn attr_float(name: &str, v: f32) -> AttributeProto {
    AttributeProto {
        f: v,
        ..attr(name, AttributeType::Float)
    }
}

/// A string attribute.
pub fn attr_string(name: &str, v: &str) -> AttributeProto {
    AttributeProto {
        s: v.as_bytes().to_vec(),
        ..attr(name, AttributeType::String)
    }
}

fn dim(v: Option<usize>, sym: &str) -> Dimension {
    let value = match v {
        Some(n) => DimValue::DimValue(n as i64),
        None => DimValue::DimParam(sym.into()),
    };
    Dimension {
        value: Some(value),
        ..Default::default()
    }
}

fn value_info(name: &str, dims: Vec<Dimension>) -> ValueInfoProto {
    let tensor = type_proto::Tensor {
        elem_type: DataType::Float as i32,
        shape: Some(TensorShapeProto { dim: dims }),
    };
    let ty = TypeProto {
        value: Some(type_proto::Value::TensorType(tensor)),
        ..Default::default()
    };
    ValueInfoProto {
        name: name.into(),
        r#type: Some(ty),
        ..Default::default()
    }
}

fn pad_attrs(padding: Padding, attrs: &mut Vec<AttributeProto>) {
    match padding {
        Padding::Explicit([t, l, b, r]) => {
            attrs.push(attr_ints("pads", &[t as i64, l as i64, b as i64, r as i64]))
        }
        Padding::SameUpper => attrs.push(attr_string("auto_pad", "SAME_UPPER")),
        Padding::Valid => attrs.push(attr_string("auto_pad", "VALID")),
    }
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
mod tests {
    use super::*;

    #[test]
    fn batch_norm_folds_into_weights_and_bias() {
        let mut c = Conv2d::new([2, 1, 1, 1], vec![2.0, 3.0], Some(vec![1.0, 0.0])).unwrap();
        let bn = BatchNorm {
            gamma: vec![2.0, 1.0],
            beta: vec![0.5, -1.0],
            mean: vec![1.0, 2.0],
            var: vec![4.0, 1.0],
            eps: 0.0,
        };
        c.fold_bn(&bn).unwrap();
        // y = (w x + b - mean) / sqrt(var) * gamma + beta
        assert_eq!(c.weight, [2.0, 3.0]);
        assert_eq!(c.bias.unwrap(), [0.5, -3.0]);
        assert!(Conv2d::new([2, 1, 1, 1], vec![0.0; 3], None).is_err());
    }

    #[test]
    fn relu6_bounds_are_shared_and_output_is_renamed() {
        let mut b = Builder::new("t", InputShape::nchw(None, 3, Some(4), Some(4)));
        let x = b.input_name();
        let y = b.relu6(&x);
        let y = b.relu6(&y);
        b.output(&y, Some(3));
        let g = b.finish().graph.unwrap();
        assert_eq!(g.initializer.len(), 2);
        assert_eq!(g.node[1].output, ["output"]);
        assert_eq!(g.output[0].name, "output");
    }
}
