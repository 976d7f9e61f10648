//! Reading an ONNX node's attributes and a float initializer's values.

use anyhow::{bail, ensure, Result};
use tract_onnx::pb::{tensor_proto::DataType, NodeProto, TensorProto};

use super::Pads;

/// An initializer's values as f32.
pub fn floats(t: &TensorProto) -> Result<Vec<f32>> {
    ensure!(
        t.data_type == DataType::Float as i32,
        "initializer {} is not float32 (data type {})",
        t.name,
        t.data_type
    );
    if !t.float_data.is_empty() {
        return Ok(t.float_data.clone());
    }
    ensure!(
        t.raw_data.len().is_multiple_of(4),
        "initializer {} has {} raw bytes, not a whole number of floats",
        t.name,
        t.raw_data.len()
    );
    Ok(t.raw_data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

pub(super) fn ints(node: &NodeProto, name: &str) -> Option<Vec<i64>> {
    node.attribute
        .iter()
        .find(|a| a.name == name)
        .map(|a| a.ints.clone())
}

pub(super) fn int(node: &NodeProto, name: &str) -> Option<i64> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.i)
}

pub(super) fn float(node: &NodeProto, name: &str) -> Option<f32> {
    node.attribute.iter().find(|a| a.name == name).map(|a| a.f)
}

pub(super) fn pads(node: &NodeProto) -> Result<Pads> {
    let auto = node.attribute.iter().find(|a| a.name == "auto_pad");
    match auto
        .map(|a| String::from_utf8_lossy(&a.s).to_string())
        .as_deref()
    {
        Some("SAME_UPPER") => Ok(Pads::Same { upper: true }),
        Some("SAME_LOWER") => Ok(Pads::Same { upper: false }),
        Some("VALID") => Ok(Pads::Explicit([0; 4])),
        None | Some("NOTSET") | Some("") => {
            let p = ints(node, "pads").unwrap_or_else(|| vec![0; 4]);
            ensure!(
                p.len() == 4 && p.iter().all(|&v| v >= 0),
                "node {}: pads {p:?} are not 2-D",
                node.name
            );
            Ok(Pads::Explicit([p[0], p[1], p[2], p[3]].map(|v| v as usize)))
        }
        Some(other) => bail!("node {}: auto_pad {other} is not supported", node.name),
    }
}
