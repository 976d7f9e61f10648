//! Reader for PyTorch checkpoints (`torch.save` of a state dict) without PyTorch.
//!
//! Both layouts are read: the legacy stream (magic-number pickle, protocol pickle, sys-info
//! pickle, the main pickle, a pickle of storage keys, then for each key an `i64` element
//! count and the raw little-endian data) and the zip archive of PyTorch ≥ 1.6
//! (`*/data.pkl` + `*/data/<key>`, stored uncompressed). The main pickle is run by a minimal
//! pickle VM that knows only what `torch.save` emits; tensors are rebuilt from
//! `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)` honouring offsets
//! and strides. Anything else — truncation, unknown opcodes, foreign pickles, unsupported
//! dtypes — is an error that names the problem.

use anyhow::{anyhow, bail, Context, Result};
use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::rc::Rc;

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
        Tensor { shape, data, dtype: "FloatStorage".into() }
    }

    /// Whether it was stored as a floating-point type (float/double/half/bfloat16).
    pub fn is_float(&self) -> bool {
        matches!(self.dtype.as_str(), "FloatStorage" | "DoubleStorage" | "HalfStorage" | "BFloat16Storage")
    }
}

/// Parameter name → tensor, as `model.state_dict()` (nested dicts flattened with dots).
pub type StateDict = BTreeMap<String, Tensor>;

const LEGACY_MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];
const MAX_DEPTH: usize = 64;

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
        bail!("this is the tar checkpoint layout of PyTorch < 0.4, which is not supported; re-save it with a recent torch.save");
    }
    if bytes.first() != Some(&0x80) {
        let head: Vec<String> = bytes.iter().take(8).map(|b| format!("{b:02x}")).collect();
        bail!("not a PyTorch checkpoint: it starts with bytes [{}], neither a pickle nor a zip archive", head.join(" "));
    }
    let mut r = Reader { b: bytes, pos: 0, elems: HashMap::new() };
    match unpickle(&mut r).context("magic-number pickle")? {
        Val::BigInt(m) if m == LEGACY_MAGIC => {}
        _ => bail!("a pickle, but not a PyTorch checkpoint (no legacy magic number)"),
    }
    match unpickle(&mut r).context("protocol-version pickle")? {
        Val::Int(1001) => {}
        v => bail!("unsupported legacy protocol version {v:?} (expected 1001)"),
    }
    if let Val::Dict(d) = unpickle(&mut r).context("sys-info pickle")? {
        if d.borrow().iter().any(|(k, v)| matches!((k, v), (Val::Str(k), Val::Bool(false)) if k == "little_endian")) {
            bail!("big-endian checkpoints are not supported");
        }
    }
    let main = unpickle(&mut r).context("main pickle")?;
    let keys = match unpickle(&mut r).context("storage-key pickle")? {
        Val::List(l) => l.borrow().iter().map(|v| v.as_str().map(str::to_string)).collect::<Result<Vec<_>>>()?,
        _ => bail!("storage-key pickle is not a list"),
    };
    let mut storages = HashMap::new();
    for key in keys {
        let n = u64::from_le_bytes(r.take(8).with_context(|| format!("size of storage {key}"))?.try_into()?);
        let elem = r.elems.get(&key).copied().ok_or_else(|| anyhow!("storage {key} is not used by any tensor"))?;
        let len = usize::try_from(n).ok().and_then(|n| n.checked_mul(elem)).ok_or_else(|| anyhow!("storage {key} is too large"))?;
        let data = r.take(len).with_context(|| format!("data of storage {key} ({n} elements)"))?;
        storages.insert(key, data);
    }
    to_state_dict(&main, &|key| storages.get(key).copied().ok_or_else(|| anyhow!("storage {key} has no data")))
}

fn parse_zip_checkpoint(bytes: &[u8]) -> Result<StateDict> {
    let entries = zip_entries(bytes).context("reading the zip checkpoint layout")?;
    let (pkl_name, pkl) = entries
        .iter()
        .find(|(n, _)| n == "data.pkl" || n.ends_with("/data.pkl"))
        .ok_or_else(|| anyhow!("zip archive without data.pkl: not a PyTorch checkpoint"))?;
    let prefix = &pkl_name[..pkl_name.len() - "data.pkl".len()];
    if let Some((_, b)) = entries.iter().find(|(n, _)| *n == format!("{prefix}byteorder")) {
        if b.starts_with(b"big") {
            bail!("big-endian checkpoints are not supported");
        }
    }
    let mut r = Reader { b: pkl, pos: 0, elems: HashMap::new() };
    let main = unpickle(&mut r).context("data.pkl")?;
    let lookup = |key: &str| -> Result<&[u8]> {
        let name = format!("{prefix}data/{key}");
        entries.iter().find(|(n, _)| *n == name).map(|(_, b)| *b).ok_or_else(|| anyhow!("zip archive has no {name}"))
    };
    to_state_dict(&main, &lookup)
}

fn le16(b: &[u8], at: usize) -> Result<usize> {
    Ok(u16::from_le_bytes(b.get(at..at + 2).ok_or_else(|| anyhow!("truncated zip"))?.try_into()?) as usize)
}

fn le32(b: &[u8], at: usize) -> Result<usize> {
    Ok(u32::from_le_bytes(b.get(at..at + 4).ok_or_else(|| anyhow!("truncated zip"))?.try_into()?) as usize)
}

fn le64(b: &[u8], at: usize) -> Result<usize> {
    let v = u64::from_le_bytes(b.get(at..at + 8).ok_or_else(|| anyhow!("truncated zip"))?.try_into()?);
    usize::try_from(v).map_err(|_| anyhow!("zip offset out of range"))
}

/// Names and contents of the stored (uncompressed) entries of a zip archive (zip64 aware).
fn zip_entries(b: &[u8]) -> Result<Vec<(String, &[u8])>> {
    let eocd = (0..b.len().saturating_sub(21)).rev().find(|&i| b[i..].starts_with(b"PK\x05\x06"));
    let eocd = eocd.ok_or_else(|| anyhow!("no end-of-central-directory record (truncated zip?)"))?;
    let (mut count, mut cd) = (le16(b, eocd + 10)?, le32(b, eocd + 16)?);
    if cd == 0xFFFF_FFFF || count == 0xFFFF {
        let loc = eocd.checked_sub(20).filter(|&l| b[l..].starts_with(b"PK\x06\x07")).ok_or_else(|| anyhow!("bad zip64 locator"))?;
        let rec = le64(b, loc + 8)?;
        if !b.get(rec..).is_some_and(|s| s.starts_with(b"PK\x06\x06")) {
            bail!("bad zip64 end-of-central-directory record");
        }
        (count, cd) = (le64(b, rec + 32)?, le64(b, rec + 48)?);
    }
    let mut out = Vec::new();
    let mut p = cd;
    for _ in 0..count {
        if !b.get(p..).is_some_and(|s| s.starts_with(b"PK\x01\x02")) {
            bail!("corrupt zip central directory at byte {p}");
        }
        let (method, mut size, name_len, extra_len, comment_len) =
            (le16(b, p + 10)?, le32(b, p + 20)?, le16(b, p + 28)?, le16(b, p + 30)?, le16(b, p + 32)?);
        let mut local = le32(b, p + 42)?;
        let name = String::from_utf8_lossy(b.get(p + 46..p + 46 + name_len).ok_or_else(|| anyhow!("truncated zip"))?).into_owned();
        let (mut e, end) = (p + 46 + name_len, p + 46 + name_len + extra_len);
        while e + 4 <= end {
            let (id, len) = (le16(b, e)?, le16(b, e + 2)?);
            if id == 1 {
                let mut f = e + 4;
                for field in [0usize, 1, 2] {
                    let v = [le32(b, p + 24)?, size, local][field];
                    if v == 0xFFFF_FFFF {
                        let x = le64(b, f)?;
                        f += 8;
                        match field {
                            1 => size = x,
                            2 => local = x,
                            _ => {}
                        }
                    }
                }
            }
            e += 4 + len;
        }
        if method != 0 {
            bail!("zip entry {name} is compressed (method {method}); PyTorch writes stored entries only");
        }
        let data = local + 30 + le16(b, local + 26)? + le16(b, local + 28)?;
        out.push((name, b.get(data..data + size).ok_or_else(|| anyhow!("zip entry data out of range (truncated file?)"))?));
        p = end + comment_len;
    }
    Ok(out)
}

#[derive(Debug, Clone)]
enum Val {
    None,
    Bool(bool),
    Int(i64),
    BigInt(Vec<u8>),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Rc<Vec<Val>>),
    List(Rc<RefCell<Vec<Val>>>),
    Dict(Rc<RefCell<Vec<(Val, Val)>>>),
    Global(Rc<str>),
    Storage(Rc<(String, String, usize)>), // dtype, key, element offset
    Tensor(Rc<TensorRef>),
    Object(Rc<str>),
}

#[derive(Debug)]
struct TensorRef {
    dtype: String,
    key: String,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

impl Val {
    fn kind(&self) -> String {
        match self {
            Val::Tuple(_) => "tuple".into(),
            Val::List(_) => "list".into(),
            Val::Dict(_) => "dict".into(),
            Val::Global(g) | Val::Object(g) => format!("object of {g}"),
            other => format!("{other:?}").chars().take(40).collect(),
        }
    }
    fn as_str(&self) -> Result<&str> {
        match self {
            Val::Str(s) => Ok(s),
            v => bail!("expected a string, found {}", v.kind()),
        }
    }
    fn as_usize(&self) -> Result<usize> {
        match self {
            Val::Int(i) if *i >= 0 => Ok(*i as usize),
            v => bail!("expected a non-negative integer, found {}", v.kind()),
        }
    }
    fn usizes(&self) -> Result<Vec<usize>> {
        match self {
            Val::Tuple(t) => t.iter().map(Val::as_usize).collect(),
            v => bail!("expected a tuple of sizes, found {}", v.kind()),
        }
    }
    /// Nesting depth, capped (so that a cyclic or hostile pickle cannot exhaust the stack).
    fn depth(&self, cap: usize) -> usize {
        if cap == 0 {
            return 0;
        }
        let inner = |it: &mut dyn Iterator<Item = &Val>| it.map(|v| v.depth(cap - 1)).max().unwrap_or(0);
        1 + match self {
            Val::Tuple(t) => inner(&mut t.iter()),
            Val::List(l) => l.try_borrow().map(|l| inner(&mut l.iter())).unwrap_or(cap),
            Val::Dict(d) => d.try_borrow().map(|d| inner(&mut d.iter().flat_map(|(k, v)| [k, v]))).unwrap_or(cap),
            _ => 0,
        }
    }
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

fn decode(dtype: &str, b: &[u8]) -> f32 {
    let a = |n: usize| -> [u8; 8] {
        let mut x = [0u8; 8];
        x[..n].copy_from_slice(&b[..n]);
        x
    };
    match dtype {
        "FloatStorage" => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        "DoubleStorage" => f64::from_le_bytes(a(8)) as f32,
        "LongStorage" => i64::from_le_bytes(a(8)) as f32,
        "IntStorage" => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32,
        "ShortStorage" => i16::from_le_bytes([b[0], b[1]]) as f32,
        "BFloat16Storage" => f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16),
        "HalfStorage" => {
            let h = u16::from_le_bytes([b[0], b[1]]) as u32;
            let (sign, exp, man) = ((h & 0x8000) << 16, (h >> 10) & 0x1f, h & 0x3ff);
            match exp {
                0 => (if sign != 0 { -1.0 } else { 1.0 }) * man as f32 * 2f32.powi(-24),
                31 => f32::from_bits(sign | 0x7f80_0000 | (man << 13)),
                _ => f32::from_bits(sign | ((exp + 112) << 23) | (man << 13)),
            }
        }
        "CharStorage" => b[0] as i8 as f32,
        _ => b[0] as f32,
    }
}

fn materialize(t: &TensorRef, storage: &[u8]) -> Result<Tensor> {
    let es = elem_size(&t.dtype)?;
    let avail = storage.len() / es;
    if t.shape.len() != t.stride.len() {
        bail!("tensor has {} sizes but {} strides", t.shape.len(), t.stride.len());
    }
    let numel = t.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).filter(|&n| n <= 1 << 32);
    let numel = numel.ok_or_else(|| anyhow!("tensor of shape {:?} is too large", t.shape))?;
    if numel > 0 {
        let last = t.shape.iter().zip(&t.stride).try_fold(t.offset, |a, (&d, &s)| a.checked_add((d - 1).checked_mul(s)?));
        if last.is_none_or(|l| l >= avail) {
            bail!("tensor of shape {:?} (offset {}, strides {:?}) reaches past its storage of {avail} elements", t.shape, t.offset, t.stride);
        }
    }
    let mut data = Vec::with_capacity(numel);
    let mut idx = vec![0usize; t.shape.len()];
    for _ in 0..numel {
        let off = t.offset + idx.iter().zip(&t.stride).map(|(i, s)| i * s).sum::<usize>();
        data.push(decode(&t.dtype, &storage[off * es..off * es + es]));
        for d in (0..idx.len()).rev() {
            idx[d] += 1;
            if idx[d] < t.shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    Ok(Tensor { shape: t.shape.clone(), data, dtype: t.dtype.clone() })
}

fn to_state_dict<'a>(root: &Val, storage: &dyn Fn(&str) -> Result<&'a [u8]>) -> Result<StateDict> {
    fn walk<'a>(v: &Val, prefix: &str, out: &mut StateDict, st: &dyn Fn(&str) -> Result<&'a [u8]>, depth: usize) -> Result<()> {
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
                    let bytes = st(&t.key)?;
                    out.insert(name.clone(), materialize(t, bytes).with_context(|| format!("tensor {name}"))?);
                }
                Val::Dict(_) => walk(v, &format!("{name}."), out, st, depth + 1)?,
                _ => {}
            }
        }
        Ok(())
    }
    let mut out = StateDict::new();
    match root {
        Val::Dict(_) => walk(root, "", &mut out, storage, 0)?,
        v => bail!("the checkpoint holds a {}, not a state dict (save model.state_dict(), not the model)", v.kind()),
    }
    if out.is_empty() {
        bail!("the checkpoint's dict holds no tensors: not a state dict");
    }
    Ok(out)
}

struct Reader<'a> {
    b: &'a [u8],
    pos: usize,
    /// Element size of every storage met so far (the legacy data section needs them).
    elems: HashMap<String, usize>,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let s = self.pos.checked_add(n).and_then(|e| self.b.get(self.pos..e));
        let s = s.ok_or_else(|| anyhow!("truncated: needed {n} bytes at byte {} of {}", self.pos, self.b.len()))?;
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<usize> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into()?) as usize)
    }
    fn line(&mut self) -> Result<String> {
        let rest = &self.b[self.pos..];
        let n = rest.iter().position(|&c| c == b'\n').ok_or_else(|| anyhow!("truncated: unterminated GLOBAL at byte {}", self.pos))?;
        let s = String::from_utf8(rest[..n].to_vec())?;
        self.pos += n + 1;
        Ok(s)
    }
}

