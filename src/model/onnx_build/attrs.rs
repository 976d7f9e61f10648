//! Node attributes and graph value infos.

use super::Padding;
use tract_onnx::pb::{
    attribute_proto::AttributeType, tensor_proto::DataType,
    tensor_shape_proto::dimension::Value as DimValue, tensor_shape_proto::Dimension, type_proto,
    AttributeProto, TensorShapeProto, TypeProto, ValueInfoProto,
};

pub(super) fn attr(name: &str, ty: AttributeType) -> AttributeProto {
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

pub(super) fn dim(v: Option<usize>, sym: &str) -> Dimension {
    let value = match v {
        Some(n) => DimValue::DimValue(n as i64),
        None => DimValue::DimParam(sym.into()),
    };
    Dimension {
        value: Some(value),
        ..Default::default()
    }
}

pub(super) fn value_info(name: &str, dims: Vec<Dimension>) -> ValueInfoProto {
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

pub(super) fn pad_attrs(padding: Padding, attrs: &mut Vec<AttributeProto>) {
    match padding {
        Padding::Explicit([t, l, b, r]) => {
            attrs.push(attr_ints("pads", &[t as i64, l as i64, b as i64, r as i64]))
        }
        Padding::SameUpper => attrs.push(attr_string("auto_pad", "SAME_UPPER")),
        Padding::Valid => attrs.push(attr_string("auto_pad", "VALID")),
    }
}
