//! Reader for PyTorch checkpoints (`torch.save` of a state dict) without PyTorch.
//!
//! Both layouts are read: the legacy stream (magic-number pickle, protocol pickle, sys-info
//! pickle, the main pickle, a pickle of storage keys, then for each key an `i64` element
//! count and the raw little-endian data) and the zip archive of PyTorch ≥ 1.6
//! (`*/data.pkl` + `*/data/<key>`, stored uncompressed). The main pickle is run by a minimal
//! pickle VM that knows only what `torch.save` emits; tensors are rebuilt from
//! `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)` honouring offsets
//! and strides. Unlike `torch.load`, nothing a pickle names is ever imported or run: a global
//! other than the tensor rebuilds, the storage types and plain containers
//! ([`globals`]) is refused with its `module.name`. Anything else — truncation, unknown
//! opcodes, foreign pickles, unsupported dtypes — is an error that names the problem.
//!
//! [`load_checkpoint`] opens any checkpoint layout by its first bytes: these two, Lightning
//! `.ckpt` files (the weights under `state_dict`) and `.safetensors`.

mod checkpoint;
mod globals;
mod pickle;
mod reader;
mod safetensors;
mod zip;

pub use checkpoint::{
    detect, load_checkpoint, parse_checkpoint, unwrap_state_dict, CheckpointFormat, WRAPPERS,
};
pub use safetensors::parse_safetensors;

use anyhow::{anyhow, bail, Context, Result};
use pickle::{unpickle, TensorRef, Val};
use reader::Reader;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use zip::parse_zip_checkpoint;

/// One tensor of a state dict, converted to `f32`, row-major (contiguous).
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    /// Dimensions (empty for a scalar).
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values.
    pub data: Vec<f32>,
    /// The PyTorch storage type it was stored as (`FloatStorage`, `LongStorage`, …).
    pub dtype: String,
}

impl Tensor {
    /// A `FloatStorage` tensor.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        Tensor {
            shape,
            data,
            dtype: "FloatStorage".into(),
        }
    }

    /// Whether it was stored as a floating-point type (float/double/half/bfloat16).
    pub fn is_float(&self) -> bool {
        matches!(
            self.dtype.as_str(),
            "FloatStorage" | "DoubleStorage" | "HalfStorage" | "BFloat16Storage"
        )
    }
}

/// Parameter name → tensor, as `model.state_dict()` (nested dicts flattened with dots).
pub type StateDict = BTreeMap<String, Tensor>;

const LEGACY_MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];

/// Reads a checkpoint file.
pub fn load_pth(path: &Path) -> Result<StateDict> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    parse_pth(&bytes).with_context(|| format!("reading PyTorch checkpoint {}", path.display()))
}

/// Parses checkpoint bytes (legacy or zip layout).
pub fn parse_pth(bytes: &[u8]) -> Result<StateDict> {
    if bytes.starts_with(b"PK\x03\x04") {
        return parse_zip_checkpoint(bytes);
    }
    if bytes.get(257..262) == Some(b"ustar") {
        bail!(
            "this is the tar checkpoint layout of PyTorch < 0.4, which is not supported; \
             re-save it with a recent torch.save"
        );
    }
    if bytes.is_empty() {
        bail!("empty file: not a PyTorch checkpoint");
    }
    if bytes[0] != 0x80 {
        let head: Vec<String> = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
        let head = head.join(" ");
        bail!(
            "not a PyTorch checkpoint: it starts with bytes [{head}], neither a pickle nor a zip"
        );
    }
    let mut r = Reader {
        b: bytes,
        pos: 0,
        elems: HashMap::new(),
    };
    match unpickle(&mut r).context("magic-number pickle")? {
        Val::BigInt(m) if m == LEGACY_MAGIC => {}
        _ => bail!("a pickle, but not a PyTorch checkpoint (no legacy magic number)"),
    }
    match unpickle(&mut r).context("protocol-version pickle")? {
        Val::Int(1001) => {}
        // `kind`, not `{v:?}`: a list that holds itself would format forever.
        v => bail!(
            "unsupported legacy protocol version {} (expected 1001)",
            v.kind()
        ),
    }
    if let Val::Dict(d) = unpickle(&mut r).context("sys-info pickle")? {
        if d.borrow()
            .iter()
            .any(|(k, v)| matches!((k, v), (Val::Str(k), Val::Bool(false)) if k == "little_endian"))
        {
            bail!("big-endian checkpoints are not supported");
        }
    }
    let main = unpickle(&mut r).context("main pickle")?;
    let keys = match unpickle(&mut r).context("storage-key pickle")? {
        Val::List(l) => l
            .borrow()
            .iter()
            .map(|v| v.as_str().map(str::to_string))
            .collect::<Result<Vec<_>>>()?,
        _ => bail!("storage-key pickle is not a list"),
    };
    let mut storages = HashMap::new();
    for key in keys {
        let n = u64::from_le_bytes(
            r.take(8)
                .with_context(|| format!("size of storage {key}"))?
                .try_into()?,
        );
        let elem = r
            .elems
            .get(&key)
            .copied()
            .ok_or_else(|| anyhow!("storage {key} is not used by any tensor"))?;
        let len = usize::try_from(n)
            .ok()
            .and_then(|n| n.checked_mul(elem))
            .ok_or_else(|| anyhow!("storage {key} is too large"))?;
        let data = r
            .take(len)
            .with_context(|| format!("data of storage {key} ({n} elements)"))?;
        storages.insert(key, data);
    }
    let storage = |key: &str| {
        storages
            .get(key)
            .copied()
            .ok_or_else(|| anyhow!("storage {key} has no data"))
    };
    to_state_dict(&main, &storage, bytes.len())
}

fn elem_size(dtype: &str) -> Result<usize> {
    Ok(match dtype {
        "DoubleStorage" | "LongStorage" => 8,
        "FloatStorage" | "IntStorage" => 4,
        "HalfStorage" | "BFloat16Storage" | "ShortStorage" => 2,
        "CharStorage" | "ByteStorage" | "BoolStorage" => 1,
        other => bail!("unsupported tensor dtype {other}"),
    })
}

fn half(b: &[u8]) -> f32 {
    let h = u16::from_le_bytes([b[0], b[1]]) as u32;
    let (sign, exp, man) = ((h & 0x8000) << 16, (h >> 10) & 0x1f, h & 0x3ff);
    match exp {
        0 => (if sign != 0 { -1.0 } else { 1.0 }) * man as f32 * 2f32.powi(-24),
        31 => f32::from_bits(sign | 0x7f80_0000 | (man << 13)),
        _ => f32::from_bits(sign | ((exp + 112) << 23) | (man << 13)),
    }
}

/// Converter of one little-endian element of `dtype` to f32 (`elem_size` has checked the name).
fn decoder(dtype: &str) -> fn(&[u8]) -> f32 {
    match dtype {
        "FloatStorage" => |b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        "DoubleStorage" => {
            |b| f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
        }
        "LongStorage" => {
            |b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
        }
        "IntStorage" => |b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        "ShortStorage" => |b| i16::from_le_bytes([b[0], b[1]]) as f32,
        "BFloat16Storage" => |b| f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16),
        "HalfStorage" => half,
        "CharStorage" => |b| b[0] as i8 as f32,
        _ => |b| b[0] as f32,
    }
}

/// Most values all the tensors of a checkpoint of `file_len` bytes may hold together: one per
/// byte of the file (every dtype takes at least a byte per element), plus 16 M for views that
/// repeat their storage (stride 0, one storage under many names). Without it, a 1 KB file
/// of stride-0 tensors asked for 17 GB.
fn element_budget(file_len: usize) -> usize {
    file_len.saturating_add(1 << 24)
}

/// The tensor `t` over `storage`, taking its element count from `budget`.
fn materialize(t: &TensorRef, storage: &[u8], budget: &mut usize) -> Result<Tensor> {
    let es = elem_size(&t.dtype)?;
    let avail = storage.len() / es;
    if t.shape.len() != t.stride.len() {
        bail!(
            "tensor has {} sizes but {} strides",
            t.shape.len(),
            t.stride.len()
        );
    }
    let numel = t
        .shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .filter(|&n| n <= 1 << 32);
    let numel = numel.ok_or_else(|| anyhow!("tensor of shape {:?} is too large", t.shape))?;
    if numel > *budget {
        bail!(
            "tensor of shape {:?} has {numel} elements, more than the checkpoint's data can \
             hold ({} left): its strides repeat a small storage",
            t.shape,
            *budget
        );
    }
    *budget -= numel;
    if numel > 0 {
        let last = t
            .shape
            .iter()
            .zip(&t.stride)
            .try_fold(t.offset, |a, (&d, &s)| {
                a.checked_add((d - 1).checked_mul(s)?)
            });
        if last.is_none_or(|l| l >= avail) {
            let (shape, offset, stride) = (&t.shape, t.offset, &t.stride);
            bail!(
                "tensor of shape {shape:?} (offset {offset}, strides {stride:?}) reaches past \
                 its storage of {avail} elements"
            );
        }
    }
    let dec = decoder(&t.dtype);
    let mut data = Vec::with_capacity(numel);
    let mut idx = vec![0usize; t.shape.len()];
    for _ in 0..numel {
        let off = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
        data.push(dec(&storage[off * es..off * es + es]));
        for d in (0..idx.len()).rev() {
            idx[d] += 1;
            if idx[d] < t.shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    Ok(Tensor {
        shape: t.shape.clone(),
        data,
        dtype: t.dtype.clone(),
    })
}

/// The state dict of the main pickle `root`; `file_len` bounds the values it may hold.
fn to_state_dict<'a>(
    root: &Val,
    storage: &dyn Fn(&str) -> Result<&'a [u8]>,
    file_len: usize,
) -> Result<StateDict> {
    struct Walk<'s, 'a> {
        out: StateDict,
        st: &'s dyn Fn(&str) -> Result<&'a [u8]>,
        budget: usize,
    }
    fn walk(v: &Val, prefix: &str, w: &mut Walk<'_, '_>, depth: usize) -> Result<()> {
        let Val::Dict(d) = v else { return Ok(()) };
        if depth > 8 {
            return Ok(());
        }
        for (k, v) in d.borrow().iter() {
            let name = match k {
                Val::Str(s) => format!("{prefix}{s}"),
                Val::Int(i) => format!("{prefix}{i}"),
                _ => continue,
            };
            match v {
                Val::Tensor(t) => {
                    let bytes = (w.st)(&t.key)?;
                    let tensor = materialize(t, bytes, &mut w.budget)
                        .with_context(|| format!("tensor {name}"))?;
                    w.out.insert(name, tensor);
                }
                Val::Dict(_) => walk(v, &format!("{name}."), w, depth + 1)?,
                _ => {}
            }
        }
        Ok(())
    }
    let mut w = Walk {
        out: StateDict::new(),
        st: storage,
        budget: element_budget(file_len),
    };
    match root {
        Val::Dict(_) => walk(root, "", &mut w, 0)?,
        v => bail!(
            "the checkpoint holds a {}, not a state dict (save model.state_dict(), not the model)",
            v.kind()
        ),
    }
    if w.out.is_empty() {
        bail!("the checkpoint's dict holds no tensors: not a state dict");
    }
    Ok(w.out)
}
#[cfg(test)]
pub(crate) mod checkpoint_tests;
#[cfg(test)]
mod refusal_tests;
#[cfg(test)]
mod tests;
