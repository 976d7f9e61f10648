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
        v => bail!("unsupported legacy protocol version {v:?} (expected 1001)"),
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
    to_state_dict(&main, &|key| {
        storages
            .get(key)
            .copied()
            .ok_or_else(|| anyhow!("storage {key} has no data"))
    })
}

fn parse_zip_checkpoint(bytes: &[u8]) -> Result<StateDict> {
    let entries = zip_entries(bytes).context("reading the zip checkpoint layout")?;
    let get = |name: &str| -> Option<Result<&[u8]>> {
        let e = entries.iter().find(|e| e.name == name)?;
        Some(match (e.method, bytes.get(e.data.clone())) {
            (0, Some(d)) => Ok(d),
            (0, None) => Err(anyhow!("zip entry {name} reaches past the end of the file")),
            (m, _) => Err(anyhow!(
                "zip entry {name} is compressed (method {m}); PyTorch stores"
            )),
        })
    };
    let pkl_name = entries
        .iter()
        .map(|e| e.name.as_str())
        .find(|n| *n == "data.pkl" || n.ends_with("/data.pkl"));
    let pkl_name = pkl_name
        .ok_or_else(|| anyhow!("zip archive without data.pkl: not a PyTorch checkpoint"))?;
    let prefix = &pkl_name[..pkl_name.len() - "data.pkl".len()];
    if get(&format!("{prefix}byteorder"))
        .transpose()?
        .is_some_and(|b| b.starts_with(b"big"))
    {
        bail!("big-endian checkpoints are not supported");
    }
    let pkl = get(pkl_name).context("no data.pkl")??;
    let mut r = Reader {
        b: pkl,
        pos: 0,
        elems: HashMap::new(),
    };
    let main = unpickle(&mut r).context("data.pkl")?;
    let lookup = |key: &str| -> Result<&[u8]> {
        let name = format!("{prefix}data/{key}");
        get(&name).ok_or_else(|| anyhow!("zip archive has no {name}"))?
    };
    to_state_dict(&main, &lookup)
}

/// Reads a little-endian integer of `n` bytes at `at`; 8-byte values must lie within the file.
fn le(b: &[u8], at: usize, n: usize) -> Result<usize> {
    let s = at
        .checked_add(n)
        .and_then(|e| b.get(at..e))
        .ok_or_else(|| anyhow!("truncated zip (at byte {at})"))?;
    let v = s.iter().rev().fold(0u64, |a, &x| (a << 8) | x as u64);
    usize::try_from(v)
        .ok()
        .filter(|&v| n < 8 || v <= b.len())
        .ok_or_else(|| anyhow!("zip offset {v} out of range"))
}

struct ZipEntry {
    name: String,
    method: usize,
    data: std::ops::Range<usize>,
}

/// The entries of a zip archive from its central directory (zip64 aware).
fn zip_entries(b: &[u8]) -> Result<Vec<ZipEntry>> {
    let eocd = (0..b.len().saturating_sub(21))
        .rev()
        .find(|&i| b[i..].starts_with(b"PK\x05\x06"));
    let eocd =
        eocd.ok_or_else(|| anyhow!("no end-of-central-directory record (truncated zip?)"))?;
    let (mut count, mut p) = (le(b, eocd + 10, 2)?, le(b, eocd + 16, 4)?);
    if p == 0xFFFF_FFFF || count == 0xFFFF {
        let loc = eocd
            .checked_sub(20)
            .filter(|&l| b[l..].starts_with(b"PK\x06\x07"))
            .ok_or_else(|| anyhow!("bad zip64 locator"))?;
        let rec = le(b, loc + 8, 8)?;
        if !b[rec..].starts_with(b"PK\x06\x06") {
            bail!("bad zip64 end-of-central-directory record");
        }
        (count, p) = (le(b, rec + 32, 8)?, le(b, rec + 48, 8)?);
    }
    let mut out = Vec::new();
    for _ in 0..count {
        if !b.get(p..).is_some_and(|s| s.starts_with(b"PK\x01\x02")) {
            bail!("corrupt zip central directory at byte {p}");
        }
        let (method, name_len, extra_len, comment_len) = (
            le(b, p + 10, 2)?,
            le(b, p + 28, 2)?,
            le(b, p + 30, 2)?,
            le(b, p + 32, 2)?,
        );
        // Uncompressed size, compressed size, local header offset (0xFFFFFFFF: see zip64 extra).
        let mut fields = [le(b, p + 24, 4)?, le(b, p + 20, 4)?, le(b, p + 42, 4)?];
        let name = b
            .get(p + 46..p + 46 + name_len)
            .ok_or_else(|| anyhow!("truncated zip"))?;
        let name = String::from_utf8_lossy(name).into_owned();
        let (mut e, end) = (p + 46 + name_len, p + 46 + name_len + extra_len);
        while e + 4 <= end {
            let (id, len) = (le(b, e, 2)?, le(b, e + 2, 2)?);
            if id == 1 {
                let mut f = e + 4;
                for v in fields.iter_mut().filter(|v| **v == 0xFFFF_FFFF) {
                    *v = le(b, f, 8)?;
                    f += 8;
                }
            }
            e += 4 + len;
        }
        let [_, size, local] = fields;
        let start = local + 30 + le(b, local + 26, 2)? + le(b, local + 28, 2)?;
        out.push(ZipEntry {
            name,
            method,
            data: start..start + size,
        });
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
    Str(String),
    /// A float or byte string: never needed by a state dict, kept opaque.
    Opaque,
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
        let inner =
            |it: &mut dyn Iterator<Item = &Val>| it.map(|v| v.depth(cap - 1)).max().unwrap_or(0);
        1 + match self {
            Val::Tuple(t) => inner(&mut t.iter()),
            Val::List(l) => l.try_borrow().map(|l| inner(&mut l.iter())).unwrap_or(cap),
            Val::Dict(d) => d
                .try_borrow()
                .map(|d| inner(&mut d.iter().flat_map(|(k, v)| [k, v])))
                .unwrap_or(cap),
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

fn materialize(t: &TensorRef, storage: &[u8]) -> Result<Tensor> {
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

fn to_state_dict<'a>(root: &Val, storage: &dyn Fn(&str) -> Result<&'a [u8]>) -> Result<StateDict> {
    fn walk<'a>(
        v: &Val,
        prefix: &str,
        out: &mut StateDict,
        st: &dyn Fn(&str) -> Result<&'a [u8]>,
        depth: usize,
    ) -> Result<()> {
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
                    out.insert(
                        name.clone(),
                        materialize(t, bytes).with_context(|| format!("tensor {name}"))?,
                    );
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
        v => bail!(
            "the checkpoint holds a {}, not a state dict (save model.state_dict(), not the model)",
            v.kind()
        ),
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
        let s = self
            .pos
            .checked_add(n)
            .and_then(|e| self.b.get(self.pos..e));
        let s = s.ok_or_else(|| {
            anyhow!(
                "truncated file: needed {n} bytes at byte {} of {}",
                self.pos,
                self.b.len()
            )
        })?;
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
        let n = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| anyhow!("truncated file: unterminated GLOBAL at byte {}", self.pos))?;
        let s = String::from_utf8(rest[..n].to_vec())?;
        self.pos += n + 1;
        Ok(s)
    }
}

/// Runs one pickle up to its STOP opcode.
fn unpickle(r: &mut Reader) -> Result<Val> {
    let mut vm = Vm {
        r,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        at: 0,
        op: 0,
    };
    loop {
        vm.at = vm.r.pos;
        vm.op = vm.r.u8()?;
        if vm.op == b'.' {
            return vm.pop();
        }
        if let Some(v) = vm.step()? {
            vm.stack.push(v);
        }
    }
}

/// The pickle machine: a stack, marks into it, and the memo.
struct Vm<'r, 'a> {
    r: &'r mut Reader<'a>,
    stack: Vec<Val>,
    marks: Vec<usize>,
    memo: HashMap<usize, Val>,
    /// Position and value of the opcode being run, for error messages.
    at: usize,
    op: u8,
}

impl Vm<'_, '_> {
    fn malformed(&self, what: &str) -> anyhow::Error {
        anyhow!(
            "malformed pickle: {what} at opcode 0x{:02x} (byte {})",
            self.op,
            self.at
        )
    }

    fn pop(&mut self) -> Result<Val> {
        self.stack
            .pop()
            .ok_or_else(|| self.malformed("stack underflow"))
    }

    fn pop_n(&mut self, n: usize) -> Result<Vec<Val>> {
        let start = self
            .stack
            .len()
            .checked_sub(n)
            .ok_or_else(|| self.malformed("stack underflow"))?;
        Ok(self.stack.split_off(start))
    }

    fn since_mark(&mut self) -> Result<Vec<Val>> {
        let m = self.marks.pop().filter(|&m| m <= self.stack.len());
        let m = m.ok_or_else(|| self.malformed("missing MARK"))?;
        let items = self.stack.split_off(m);
        if items.iter().any(|v| v.depth(MAX_DEPTH) >= MAX_DEPTH) {
            return Err(self.malformed("nesting too deep (or cyclic)"));
        }
        Ok(items)
    }

    fn int(&mut self, n: usize) -> Result<i64> {
        let b = self.r.take(n)?;
        if n > 8 {
            return Err(self.malformed("integer too large"));
        }
        let fill = if b.last().is_some_and(|&x| x & 0x80 != 0) {
            0xff
        } else {
            0
        };
        let mut x = [fill; 8];
        x[..n].copy_from_slice(b);
        Ok(i64::from_le_bytes(x))
    }

    /// One opcode; returns the value it pushes, if any.
    fn step(&mut self) -> Result<Option<Val>> {
        let v = match self.op {
            0x80 => match self.r.u8()? {
                0..=5 => return Ok(None),
                p => bail!("unsupported pickle protocol {p}"),
            },
            0x95 => return self.r.take(8).map(|_| None), // FRAME
            b'(' => {
                self.marks.push(self.stack.len());
                return Ok(None);
            }
            b'}' => Val::Dict(Rc::default()),
            b']' => Val::List(Rc::default()),
            b')' => Val::Tuple(Rc::default()),
            b'N' => Val::None,
            0x88 | 0x89 => Val::Bool(self.op == 0x88),
            b'J' => Val::Int(i32::from_le_bytes(self.r.take(4)?.try_into()?) as i64),
            b'K' => Val::Int(self.r.u8()? as i64),
            b'M' => Val::Int(u16::from_le_bytes(self.r.take(2)?.try_into()?) as i64),
            0x8a => {
                let n = self.r.u8()? as usize;
                if n > 8 {
                    Val::BigInt(self.r.take(n)?.to_vec())
                } else {
                    Val::Int(self.int(n)?)
                }
            }
            b'G' => self.r.take(8).map(|_| Val::Opaque)?,
            b'X' | 0x8c | b'U' | b'T' | b'C' | b'B' => {
                let short = matches!(self.op, 0x8c | b'U' | b'C');
                let n = if short {
                    self.r.u8()? as usize
                } else {
                    self.r.u32()?
                };
                let b = self.r.take(n)?;
                if matches!(self.op, b'X' | 0x8c) {
                    let s = std::str::from_utf8(b).map_err(|_| self.malformed("invalid UTF-8"))?;
                    Val::Str(s.to_string())
                } else {
                    Val::Opaque
                }
            }
            b'q' | b'r' | 0x94 => {
                let idx = match self.op {
                    b'q' => self.r.u8()? as usize,
                    b'r' => self.r.u32()?,
                    _ => self.memo.len(),
                };
                let top = self
                    .stack
                    .last()
                    .ok_or_else(|| self.malformed("stack underflow"))?;
                self.memo.insert(idx, top.clone());
                return Ok(None);
            }
            b'h' | b'j' => {
                let idx = if self.op == b'h' {
                    self.r.u8()? as usize
                } else {
                    self.r.u32()?
                };
                let v = self.memo.get(&idx).cloned();
                v.ok_or_else(|| self.malformed(&format!("memo entry {idx} read before written")))?
            }
            b'c' => Val::Global(format!("{}.{}", self.r.line()?, self.r.line()?).into()),
            0x93 => {
                let pair = self.pop_n(2)?; // module, name
                Val::Global(format!("{}.{}", pair[0].as_str()?, pair[1].as_str()?).into())
            }
            b't' => Val::Tuple(Rc::new(self.since_mark()?)),
            0x85..=0x87 => {
                let items = self.pop_n((self.op - 0x84) as usize)?;
                if items.iter().any(|v| v.depth(MAX_DEPTH) >= MAX_DEPTH) {
                    return Err(self.malformed("nesting too deep"));
                }
                Val::Tuple(Rc::new(items))
            }
            b'0' => return self.pop().map(|_| None),
            b'Q' => {
                let pid = self.pop()?;
                self.persistent(&pid)
                    .with_context(|| format!("persistent id at byte {}", self.at))?
            }
            b'R' | 0x81 => {
                let args = self.pop()?;
                let f = self.pop()?;
                reduce(&f, &args).with_context(|| format!("at byte {}", self.at))?
            }
            // BUILD: the state (dict attributes such as `_metadata`) is not needed.
            b'b' => return self.pop().map(|_| None),
            b's' | b'u' => {
                let items = if self.op == b's' {
                    self.pop_n(2)?
                } else {
                    self.since_mark()?
                };
                self.set_items(items)?;
                return Ok(None);
            }
            b'a' | b'e' => {
                let items = if self.op == b'a' {
                    self.pop_n(1)?
                } else {
                    self.since_mark()?
                };
                let Some(Val::List(l)) = self.stack.last() else {
                    return Err(self.malformed("APPEND on a non-list"));
                };
                let mut l = l
                    .try_borrow_mut()
                    .map_err(|_| self.malformed("cyclic list"))?;
                l.extend(items);
                return Ok(None);
            }
            other => bail!(
                "unsupported pickle opcode 0x{other:02x} at byte {}: not a state dict, or corrupt",
                self.at
            ),
        };
        Ok(Some(v))
    }

    fn set_items(&mut self, items: Vec<Val>) -> Result<()> {
        if items.len() % 2 == 1 || items.iter().any(|v| v.depth(MAX_DEPTH) >= MAX_DEPTH) {
            return Err(self.malformed("bad SETITEMS"));
        }
        let Some(Val::Dict(d)) = self.stack.last() else {
            return Err(self.malformed("SETITEM on a non-dict"));
        };
        let mut d = d
            .try_borrow_mut()
            .map_err(|_| self.malformed("cyclic dict"))?;
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.push((k, v));
        }
        Ok(())
    }

    /// `('storage', torch.XStorage, key, location, numel[, view])`.
    fn persistent(&mut self, pid: &Val) -> Result<Val> {
        let Val::Tuple(t) = pid else {
            bail!("a {}, not a storage tuple", pid.kind())
        };
        let [Val::Str(tag), Val::Global(ty), key, _location, _numel, rest @ ..] = t.as_slice()
        else {
            bail!("not a torch storage reference");
        };
        if tag != "storage" || rest.len() > 1 {
            bail!("not a torch storage reference");
        }
        let dtype = ty.strip_prefix("torch.").unwrap_or(ty).to_string();
        let key = key.as_str()?.to_string();
        self.r.elems.insert(key.clone(), elem_size(&dtype)?);
        // A legacy storage view: (view key, element offset, size).
        let offset = match rest.first() {
            Some(Val::Tuple(view)) => view
                .get(1)
                .ok_or_else(|| anyhow!("bad storage view"))?
                .as_usize()?,
            _ => 0,
        };
        Ok(Val::Storage(Rc::new((dtype, key, offset))))
    }
}

/// Applies a callable met in a pickle; only what state dicts use is known.
fn reduce(f: &Val, args: &Val) -> Result<Val> {
    let Val::Global(name) = f else {
        bail!("REDUCE on a {}", f.kind())
    };
    let Val::Tuple(a) = args else {
        bail!(
            "REDUCE of {name} with a {} instead of an argument tuple",
            args.kind()
        )
    };
    Ok(match (&**name, a.as_slice()) {
        ("collections.OrderedDict", []) => Val::Dict(Rc::default()),
        (
            "torch._utils._rebuild_tensor_v2" | "torch._utils._rebuild_tensor",
            [st, off, size, stride, ..],
        ) => {
            let Val::Storage(s) = st else {
                bail!("{name}: first argument is a {}, not a storage", st.kind())
            };
            let (shape, stride) = (size.usizes()?, stride.usizes()?);
            let offset =
                s.2.checked_add(off.as_usize()?)
                    .ok_or_else(|| anyhow!("{name}: storage offset overflows"))?;
            Val::Tensor(Rc::new(TensorRef {
                dtype: s.0.clone(),
                key: s.1.clone(),
                offset,
                shape,
                stride,
            }))
        }
        (
            "torch._utils._rebuild_parameter" | "torch._utils._rebuild_parameter_with_state",
            [data, ..],
        ) => data.clone(),
        (n, _) if n.starts_with("torch._utils._rebuild") => {
            bail!("unsupported tensor kind {n} (quantized or sparse?)")
        }
        (n, _) => Val::Object(n.into()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(bytes: &[u8]) -> Result<Val> {
        unpickle(&mut Reader {
            b: bytes,
            pos: 0,
            elems: HashMap::new(),
        })
    }

    #[test]
    fn pickle_scalars_memo_and_containers() {
        // {"a": (-1, -2, 300), "b": memo[1]} with LONG1, BININT, BININT2 and BINGET.
        let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01J\xff\xff\xff\xff\x8a\x01\xfe\
                  M,\x01\x87q\x02U\x01bh\x01u.";
        let Val::Dict(d) = run(p).unwrap() else {
            panic!("not a dict")
        };
        let d = d.borrow();
        let Val::Tuple(t) = &d[0].1 else {
            panic!("not a tuple")
        };
        assert!(matches!(
            t.as_slice(),
            [Val::Int(-1), Val::Int(-2), Val::Int(300)]
        ));
        assert!(matches!(&d[1].1, Val::Str(s) if s == "a"));
        assert!(run(b"\x80\x02h\x05.")
            .unwrap_err()
            .to_string()
            .contains("memo entry 5"));
        let e = |p: &[u8]| run(p).unwrap_err().to_string();
        assert!(e(b"\x80\x02t.").contains("missing MARK"));
        assert!(e(b"\x80\x02K\x01a.").contains("APPEND on a non-list"));
        assert!(e(b"\x80\x02s.").contains("stack underflow"));
    }

    #[test]
    fn half_and_bfloat16_decode() {
        assert_eq!(half(&[0x00, 0x3c]), 1.0);
        assert_eq!(half(&[0x00, 0xc0]), -2.0);
        assert_eq!(half(&[0x01, 0x00]), 2f32.powi(-24));
        assert!(half(&[0x00, 0x7c]).is_infinite());
        assert_eq!(decoder("BFloat16Storage")(&[0x80, 0x3f]), 1.0);
        assert!(elem_size("ComplexFloatStorage").is_err());
    }
}
