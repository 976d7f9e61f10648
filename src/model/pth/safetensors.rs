//! `.safetensors` files (an 8-byte header length, a JSON header of names, dtypes, shapes and
//! byte offsets, then the raw little-endian data), read with the format's own crate, which
//! checks that the offsets tile the data exactly and match each shape × dtype before any
//! tensor is touched.

use super::{decoder, StateDict, Tensor};
use ::safetensors::{Dtype, SafeTensors};
use anyhow::{bail, Result};

/// Whether `bytes` start like a safetensors file: a header length that fits in the file,
/// followed by a JSON object.
pub(super) fn looks_like_safetensors(bytes: &[u8]) -> bool {
    let Some(n) = bytes.get(..8) else {
        return false;
    };
    let n = u64::from_le_bytes(n.try_into().unwrap_or([0; 8]));
    n >= 2 && n <= bytes.len() as u64 - 8 && bytes.get(8) == Some(&b'{')
}

/// The PyTorch storage name a safetensors dtype converts as (`None`: not supported).
fn storage_name(d: Dtype) -> Option<&'static str> {
    Some(match d {
        Dtype::F32 => "FloatStorage",
        Dtype::F16 => "HalfStorage",
        Dtype::BF16 => "BFloat16Storage",
        Dtype::F64 => "DoubleStorage",
        Dtype::I64 => "LongStorage",
        Dtype::I32 => "IntStorage",
        Dtype::I16 => "ShortStorage",
        Dtype::I8 => "CharStorage",
        Dtype::U8 => "ByteStorage",
        Dtype::BOOL => "BoolStorage",
        _ => return None,
    })
}

/// Parses the bytes of a safetensors file into a state dict (f32 values, dtype recorded).
pub fn parse_safetensors(bytes: &[u8]) -> Result<StateDict> {
    let st = match SafeTensors::deserialize(bytes) {
        Ok(st) => st,
        Err(e) => bail!("not a valid safetensors file: {e}"),
    };
    let mut out = StateDict::new();
    for (name, view) in st.iter() {
        let Some(dtype) = storage_name(view.dtype()) else {
            bail!(
                "tensor {name} has dtype {:?}, which vgloc does not read (floats: F32, F16, \
                 BF16, F64; integers; BOOL)",
                view.dtype()
            );
        };
        let size = view.dtype().bitsize() / 8; // every dtype read here is whole bytes
        let dec = decoder(dtype);
        let data = view.data().chunks_exact(size).map(dec).collect();
        out.insert(
            name.to_string(),
            Tensor {
                shape: view.shape().to_vec(),
                data,
                dtype: dtype.into(),
            },
        );
    }
    if out.is_empty() {
        bail!("the safetensors file holds no tensors");
    }
    Ok(out)
}
