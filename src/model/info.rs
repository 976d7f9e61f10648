//! Cost of an ONNX model: parameters, size, FLOPs at an input size, output shape.
//!
//! * `params`: elements of the floating-point initializers of rank ≥ 1 (scalar constants such
//!   as the ReLU6 bounds are not parameters);
//! * `size_bytes`: their bytes; reported in MB as `size_bytes / 2^20` (MiB), which is what
//!   the benchmark's tables use (ResNet-18 conv4: 10.6 MB);
//! * `flops`: 2 × the multiply-adds of every convolution and matrix product (`Conv`,
//!   `MatMul`, `Gemm`), for one image (one clip `1×F×3×H×W` for a model with a rank-5
//!   input), with the shapes inferred by tract at that input size.
//!   Element-wise ops, pooling and normalisation are not counted.

use crate::model::onnx_build::load_model;
use crate::model::{Fit, ModelCard};
use anyhow::{anyhow, bail, Context, Result};
use prost::Message;
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::Path;
use tract_onnx::pb::{tensor_proto::DataType, type_proto, ModelProto};
use tract_onnx::prelude::*;
use tract_onnx::tract_core::ops::cnn::Conv;
use tract_onnx::tract_core::ops::einsum::EinSum;
use tract_onnx::tract_core::ops::Cost;

/// What `vgloc models info` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ModelInfo {
    /// Number of parameters.
    pub params: u64,
    /// Bytes of the parameters.
    pub size_bytes: u64,
    /// `size_bytes / 2^20`.
    pub size_mb: f64,
    /// Floating-point operations for one image (2 per multiply-add).
    pub flops: u64,
    /// FLOPs by operator kind (`conv`, `matmul`).
    pub flops_by_op: BTreeMap<String, u64>,
    /// Input shape used (`1×3×H×W`).
    pub input_shape: Vec<usize>,
    /// Output shape at that input.
    pub output_shape: Vec<usize>,
    /// Number of nodes by ONNX operator.
    pub nodes: BTreeMap<String, usize>,
    /// How an image reaches the input, from the sidecar (`None`: measured at a size given
    /// by hand, or without a sidecar).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub input_fit: Option<Fit>,
}

fn elem_bytes(dt: i32) -> Option<u64> {
    match DataType::try_from(dt).ok()? {
        DataType::Float => Some(4),
        DataType::Double => Some(8),
        DataType::Float16 | DataType::Bfloat16 => Some(2),
        _ => None,
    }
}

/// The model's declared input dimensions (`None` where symbolic).
fn declared_dims(model: &ModelProto) -> Option<Vec<Option<usize>>> {
    let input = model.graph.as_ref()?.input.first()?;
    let Some(type_proto::Value::TensorType(t)) = input.r#type.as_ref()?.value.as_ref() else {
        return None;
    };
    let dims = &t.shape.as_ref()?.dim;
    Some(
        dims.iter()
            .map(|d| match d.value.as_ref()? {
                tract_onnx::pb::tensor_shape_proto::dimension::Value::DimValue(v) if *v > 0 => {
                    Some(*v as usize)
                }
                _ => None,
            })
            .collect(),
    )
}

/// The model's declared input height and width (its last two dimensions), when both are
/// fixed numbers.
pub fn declared_input_size(model: &ModelProto) -> Option<(usize, usize)> {
    let dims = declared_dims(model)?;
    let n = dims.len();
    (n >= 4).then_some(())?;
    Some((dims[n - 2]?, dims[n - 1]?))
}

/// Frames per clip of a model with a rank-5 `N×F×3×H×W` input.
pub fn declared_frames(model: &ModelProto) -> Option<usize> {
    let dims = declared_dims(model)?;
    (dims.len() == 5).then_some(())?;
    dims[1]
}

/// Info of the ONNX file at `path`; the input size is `size`, else the sidecar's, else the
/// model's declared one.
pub fn model_info(path: &Path, size: Option<(usize, usize)>) -> Result<ModelInfo> {
    let model = load_model(path)?;
    let card = match size {
        Some(_) => None,
        None => ModelCard::load_for(path)?,
    };
    let size = size.or(card
        .as_ref()
        .map(|c| (c.preprocess.height, c.preprocess.width)));
    let mut info =
        proto_info(&model, size).with_context(|| format!("measuring {}", path.display()))?;
    info.input_fit = card.map(|c| c.preprocess.fit);
    Ok(info)
}

/// Info of an in-memory model at `size` (or its declared input size).
pub fn proto_info(model: &ModelProto, size: Option<(usize, usize)>) -> Result<ModelInfo> {
    let graph = model.graph.as_ref().context("ONNX model has no graph")?;
    let (h, w) = match size.or_else(|| declared_input_size(model)) {
        Some(s) => s,
        None => {
            bail!("the model's input size is symbolic and there is no sidecar: pass --resize H W")
        }
    };
    let (mut params, mut size_bytes) = (0u64, 0u64);
    for t in graph.initializer.iter().filter(|t| !t.dims.is_empty()) {
        if let Some(b) = elem_bytes(t.data_type) {
            let n: u64 = t.dims.iter().map(|&d| d.max(0) as u64).product();
            params += n;
            size_bytes += n * b;
        }
    }
    let mut nodes = BTreeMap::new();
    for n in &graph.node {
        *nodes.entry(n.op_type.clone()).or_insert(0) += 1;
    }
    let input_shape = match declared_frames(model) {
        Some(f) => vec![1, f, 3, h, w],
        None => vec![1, 3, h, w],
    };
    let shown: Vec<String> = input_shape.iter().map(|d| d.to_string()).collect();
    let bytes = model.encode_to_vec();
    let typed = tract_onnx::onnx()
        .model_for_read(&mut bytes.as_slice())
        .and_then(|m| m.with_input_fact(0, f32::fact(&input_shape).into()))
        .and_then(|m| m.into_typed())
        .map_err(|e| {
            anyhow!(
                "tract cannot analyse the model at {}: {e:?}",
                shown.join("×")
            )
        })?;
    let mut flops_by_op = BTreeMap::new();
    for node in typed.nodes() {
        let kind = if node.op_as::<Conv>().is_some() {
            "conv"
        } else if node.op_as::<EinSum>().is_some() {
            "matmul"
        } else {
            continue;
        };
        let facts = typed
            .node_input_facts(node.id)
            .map_err(|e| anyhow!("{e:?}"))?;
        let costs = node
            .op
            .cost(&facts)
            .map_err(|e| anyhow!("cost of {}: {e:?}", node.name))?;
        for (cost, n) in costs {
            if let Cost::FMA(_) = cost {
                let n = n
                    .to_i64()
                    .map_err(|_| anyhow!("node {} has a symbolic cost {n}", node.name))?;
                *flops_by_op.entry(kind.to_string()).or_insert(0) += 2 * n.max(0) as u64;
            }
        }
    }
    let out = typed.output_fact(0).map_err(|e| anyhow!("{e:?}"))?;
    let output_shape = out
        .shape
        .as_concrete()
        .map(|s| s.to_vec())
        .context("output shape is not concrete")?;
    Ok(ModelInfo {
        params,
        size_bytes,
        size_mb: size_bytes as f64 / (1u64 << 20) as f64,
        flops: flops_by_op.values().sum(),
        flops_by_op,
        input_shape,
        output_shape,
        nodes,
        input_fit: None,
    })
}

impl std::fmt::Display for ModelInfo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let dims = |s: &[usize]| {
            s.iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join("×")
        };
        writeln!(f, "input:      {}", dims(&self.input_shape))?;
        if let (Some(fit), [.., h, w]) = (self.input_fit, self.input_shape.as_slice()) {
            writeln!(f, "fit:        {}", fit.label(*h, *w))?;
        }
        writeln!(f, "output:     {}", dims(&self.output_shape))?;
        writeln!(
            f,
            "params:     {} ({:.2} M)",
            self.params,
            self.params as f64 / 1e6
        )?;
        writeln!(
            f,
            "size:       {:.2} MB ({} bytes; MB = 2^20 bytes)",
            self.size_mb, self.size_bytes
        )?;
        write!(
            f,
            "FLOPs:      {:.2} GF (2 per multiply-add in Conv/MatMul/Gemm)",
            self.flops as f64 / 1e9
        )?;
        let ops: Vec<String> = self.nodes.iter().map(|(k, v)| format!("{k}×{v}")).collect();
        write!(f, "\nnodes:      {}", ops.join(", "))
    }
}
