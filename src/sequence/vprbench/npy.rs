//! The ground truth `.npy`: its header and the pickle of the object array, read without
//! Python.

use anyhow::{bail, ensure, Context, Result};
use std::collections::BTreeMap;
use std::path::Path;

/// Reads a VPR-Bench ground truth `.npy`: `(query_index, positive ref indices)` rows.
pub fn read_ground_truth(path: &Path) -> Result<Vec<(usize, Vec<usize>)>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    parse_ground_truth(&bytes).with_context(|| format!("parsing {}", path.display()))
}

/// [`read_ground_truth`] on the file's bytes.
pub fn parse_ground_truth(bytes: &[u8]) -> Result<Vec<(usize, Vec<usize>)>> {
    let (descr, fortran, shape, body) = npy_header(bytes)?;
    ensure!(
        descr == "|O",
        "expected a numpy object array (descr '|O'), got descr {descr:?}"
    );
    ensure!(!fortran, "Fortran-ordered object arrays are not supported");
    let value = unpickle(body)?;
    let (pshape, items) = ndarray_items(&value)?;
    ensure!(
        pshape == shape,
        "the pickled array has shape {pshape:?} but the header says {shape:?}"
    );
    let rows = match shape.as_slice() {
        [n, 2] => *n,
        _ => bail!("expected shape (N, 2) of (query_index, positives) rows, got {shape:?}"),
    };
    ensure!(
        items.len() == rows * 2,
        "{} items for shape {shape:?}",
        items.len()
    );
    let index = |v: &Val, row: usize| -> Result<usize> {
        match v {
            Val::Int(i) if *i >= 0 => Ok(*i as usize),
            other => bail!("row {row}: expected a non-negative integer index, got {other:?}"),
        }
    };
    items
        .chunks_exact(2)
        .enumerate()
        .map(|(row, pair)| {
            let q = index(&pair[0], row)?;
            let pos = match &pair[1] {
                Val::List(xs) | Val::Tuple(xs) => {
                    xs.iter().map(|x| index(x, row)).collect::<Result<_>>()?
                }
                Val::Int(_) => vec![index(&pair[1], row)?],
                other => bail!("row {row}: expected a list of ref indices, got {other:?}"),
            };
            Ok((q, pos))
        })
        .collect()
}

/// The `.npy` header: (descr, fortran_order, shape, bytes after the header).
pub(super) fn npy_header(b: &[u8]) -> Result<(String, bool, Vec<usize>, &[u8])> {
    ensure!(
        b.len() >= 10 && &b[..6] == b"\x93NUMPY",
        "not a .npy file (bad magic)"
    );
    let (len, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 => {
            ensure!(b.len() >= 12, "truncated .npy header");
            (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
        }
        v => bail!(".npy format version {v} is not supported"),
    };
    ensure!(b.len() >= start + len, "truncated .npy header");
    let header = std::str::from_utf8(&b[start..start + len]).context(".npy header is not text")?;
    let value_of = |key: &str| -> Result<&str> {
        let at = header
            .find(&format!("'{key}'"))
            .with_context(|| format!(".npy header has no '{key}': {header}"))?;
        let rest = &header[at + key.len() + 2..];
        let colon = rest.find(':').context("malformed .npy header")?;
        Ok(rest[colon + 1..].trim_start())
    };
    let descr = value_of("descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .context("malformed descr in .npy header")?
        .to_string();
    let fortran = value_of("fortran_order")?.starts_with("True");
    let shape_text = value_of("shape")?;
    let shape_text = shape_text
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .context("malformed shape in .npy header")?;
    let shape = shape_text
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().context("malformed shape in .npy header"))
        .collect::<Result<Vec<_>>>()?;
    Ok((descr, fortran, shape, &b[start + len..]))
}

/// The values the pickle machine builds.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum Val {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Bytes(Vec<u8>),
    Str(String),
    List(Vec<Val>),
    Tuple(Vec<Val>),
    Dict(Vec<(Val, Val)>),
    Global(String, String),
    /// `callable(*args)`, kept symbolic.
    Reduce(Box<Val>, Box<Val>),
    /// `obj.__setstate__(state)`, kept symbolic.
    Build(Box<Val>, Box<Val>),
    Mark,
}

/// The shape and flat items of a pickled `numpy.ndarray` of objects.
pub(super) fn ndarray_items(v: &Val) -> Result<(Vec<usize>, &[Val])> {
    let Val::Build(obj, state) = v else {
        bail!("the pickle is not a numpy array (no BUILD at the top)");
    };
    match obj.as_ref() {
        Val::Reduce(f, _) if matches!(f.as_ref(), Val::Global(m, n) if m.starts_with("numpy") && n == "_reconstruct") =>
            {}
        other => bail!("the pickle is not a numpy array: {other:?}"),
    }
    // State: (version, shape, dtype, is_fortran, data).
    let Val::Tuple(s) = state.as_ref() else {
        bail!("unexpected numpy array state");
    };
    ensure!(
        s.len() == 5,
        "unexpected numpy array state of {} items",
        s.len()
    );
    let shape = match &s[1] {
        Val::Tuple(dims) => dims
            .iter()
            .map(|d| match d {
                Val::Int(i) if *i >= 0 => Ok(*i as usize),
                other => bail!("bad dimension {other:?}"),
            })
            .collect::<Result<Vec<_>>>()?,
        other => bail!("bad array shape {other:?}"),
    };
    match &s[4] {
        Val::List(items) => Ok((shape, items)),
        other => bail!("the array data is not a list of objects: {other:?}"),
    }
}

pub(super) struct Reader<'a> {
    pub(super) b: &'a [u8],
    pub(super) at: usize,
}

impl<'a> Reader<'a> {
    pub(super) fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        ensure!(self.at + n <= self.b.len(), "pickle is truncated");
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    pub(super) fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    pub(super) fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4")))
    }
    pub(super) fn line(&mut self) -> Result<String> {
        let rest = &self.b[self.at..];
        let end = rest
            .iter()
            .position(|&c| c == b'\n')
            .context("pickle is truncated (no newline)")?;
        self.at += end + 1;
        Ok(String::from_utf8_lossy(&rest[..end]).into_owned())
    }
}

/// Deepest nesting accepted: a ground truth (an array of lists of ints) nests 6 deep. Deeper
/// values would overflow the stack when dropped or formatted (a 400 KB pickle of nested
/// empty lists did).
const MAX_DEPTH: usize = 32;

/// Nesting depth of `v`; recursion is bounded because no value on the stack or in the memo
/// is deeper than [`MAX_DEPTH`].
fn depth(v: &Val) -> usize {
    1 + match v {
        Val::List(xs) | Val::Tuple(xs) => xs.iter().map(depth).max().unwrap_or(0),
        Val::Dict(kv) => kv
            .iter()
            .map(|(k, v)| depth(k).max(depth(v)))
            .max()
            .unwrap_or(0),
        Val::Reduce(a, b) | Val::Build(a, b) => depth(a).max(depth(b)),
        _ => 0,
    }
}

/// Number of values in `v`: what a memo copy of it costs.
fn nodes(v: &Val) -> usize {
    1 + match v {
        Val::List(xs) | Val::Tuple(xs) => xs.iter().map(nodes).sum(),
        Val::Dict(kv) => kv.iter().map(|(k, v)| nodes(k) + nodes(v)).sum(),
        Val::Reduce(a, b) | Val::Build(a, b) => nodes(a) + nodes(b),
        _ => 0,
    }
}

/// Refuses to put `items` inside a container if that would nest deeper than [`MAX_DEPTH`].
fn check_nesting<'v>(items: impl IntoIterator<Item = &'v Val>) -> Result<()> {
    let deepest = items.into_iter().map(depth).max().unwrap_or(0);
    ensure!(
        deepest < MAX_DEPTH,
        "the pickle nests values deeper than {MAX_DEPTH} levels"
    );
    Ok(())
}

/// Runs the pickle in `b` and returns the value left by STOP.
pub(super) fn unpickle(b: &[u8]) -> Result<Val> {
    let mut r = Reader { b, at: 0 };
    let mut stack: Vec<Val> = Vec::new();
    let mut memo: BTreeMap<u32, Val> = BTreeMap::new();
    // The memo copies values (PUT and GET): doubling a list by GETs 30 times would take
    // 2^30 values from 200 bytes, so copies are paid from a budget proportional to the input.
    let mut copy_budget = b.len().saturating_mul(16).saturating_add(1 << 20);
    let mut copy = |v: &Val| -> Result<Val> {
        let n = nodes(v);
        ensure!(
            n <= copy_budget,
            "the pickle's memo copies more values than its size allows"
        );
        copy_budget -= n;
        Ok(v.clone())
    };
    fn pop(stack: &mut Vec<Val>) -> Result<Val> {
        stack.pop().context("pickle stack underflow")
    }
    fn pop_mark(stack: &mut Vec<Val>) -> Result<Vec<Val>> {
        let m = stack
            .iter()
            .rposition(|v| *v == Val::Mark)
            .context("pickle MARK missing")?;
        let items = stack.split_off(m + 1);
        stack.pop();
        Ok(items)
    }
    fn extend(target: &mut Val, items: Vec<Val>) -> Result<()> {
        check_nesting(&items)?;
        match target {
            Val::List(xs) => {
                xs.extend(items);
                Ok(())
            }
            other => bail!("APPEND to a non-list {other:?}"),
        }
    }
    loop {
        let op = r.u8()?;
        match op {
            0x80 => {
                r.u8()?;
            } // PROTO
            0x95 => {
                r.take(8)?;
            } // FRAME
            b'.' => return pop(&mut stack),
            b'(' => stack.push(Val::Mark),
            b'N' => stack.push(Val::None),
            0x88 => stack.push(Val::Bool(true)),
            0x89 => stack.push(Val::Bool(false)),
            b'K' => stack.push(Val::Int(r.u8()? as i64)),
            b'M' => {
                let v = u16::from_le_bytes(r.take(2)?.try_into().expect("2"));
                stack.push(Val::Int(v as i64));
            }
            b'J' => stack.push(Val::Int(r.u32()? as i32 as i64)),
            0x8a => {
                // LONG1: little-endian two's complement of n bytes.
                let n = r.u8()? as usize;
                let bytes = r.take(n)?;
                ensure!(n <= 8, "integer too large for this reader");
                let mut v: i64 = 0;
                for (i, &byte) in bytes.iter().enumerate() {
                    v |= (byte as i64) << (8 * i);
                }
                if n > 0 && n < 8 && bytes[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Val::Int(v));
            }
            b'G' => {
                let v = f64::from_be_bytes(r.take(8)?.try_into().expect("8"));
                stack.push(Val::Float(v));
            }
            b'U' | b'C' => {
                let n = r.u8()? as usize;
                stack.push(Val::Bytes(r.take(n)?.to_vec()));
            }
            b'T' | b'B' => {
                let n = r.u32()? as usize;
                stack.push(Val::Bytes(r.take(n)?.to_vec()));
            }
            0x8c => {
                let n = r.u8()? as usize;
                stack.push(Val::Str(String::from_utf8_lossy(r.take(n)?).into_owned()));
            }
            b'X' => {
                let n = r.u32()? as usize;
                stack.push(Val::Str(String::from_utf8_lossy(r.take(n)?).into_owned()));
            }
            b'c' => {
                let module = r.line()?;
                let name = r.line()?;
                stack.push(Val::Global(module, name));
            }
            0x93 => {
                let name = pop(&mut stack)?;
                let module = pop(&mut stack)?;
                match (module, name) {
                    (Val::Str(m), Val::Str(n)) => stack.push(Val::Global(m, n)),
                    other => bail!("STACK_GLOBAL on {other:?}"),
                }
            }
            b'q' => {
                let i = r.u8()? as u32;
                memo.insert(i, copy(stack.last().context("memo of empty stack")?)?);
            }
            b'r' => {
                let i = r.u32()?;
                memo.insert(i, copy(stack.last().context("memo of empty stack")?)?);
            }
            0x94 => {
                let i = memo.len() as u32;
                memo.insert(i, copy(stack.last().context("memo of empty stack")?)?);
            }
            b'h' => {
                let i = r.u8()? as u32;
                stack.push(copy(memo.get(&i).context("unknown memo key")?)?);
            }
            b'j' => {
                let i = r.u32()?;
                stack.push(copy(memo.get(&i).context("unknown memo key")?)?);
            }
            b')' => stack.push(Val::Tuple(Vec::new())),
            b']' => stack.push(Val::List(Vec::new())),
            b'}' => stack.push(Val::Dict(Vec::new())),
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                ensure!(stack.len() >= n, "pickle stack underflow");
                let items = stack.split_off(stack.len() - n);
                check_nesting(&items)?;
                stack.push(Val::Tuple(items));
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                check_nesting(&items)?;
                stack.push(Val::Tuple(items));
            }
            b'l' => {
                let items = pop_mark(&mut stack)?;
                check_nesting(&items)?;
                stack.push(Val::List(items));
            }
            b'a' => {
                let v = pop(&mut stack)?;
                extend(stack.last_mut().context("APPEND on empty stack")?, vec![v])?;
            }
            b'e' => {
                let items = pop_mark(&mut stack)?;
                extend(stack.last_mut().context("APPENDS on empty stack")?, items)?;
            }
            b's' | b'u' => {
                let items = if op == b's' {
                    let v = pop(&mut stack)?;
                    let k = pop(&mut stack)?;
                    vec![k, v]
                } else {
                    pop_mark(&mut stack)?
                };
                check_nesting(&items)?;
                match stack.last_mut() {
                    Some(Val::Dict(d)) => {
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            d.push((k, v));
                        }
                    }
                    other => bail!("SETITEM on a non-dict {other:?}"),
                }
            }
            b'R' | 0x81 => {
                let args = pop(&mut stack)?;
                let f = pop(&mut stack)?;
                check_nesting([&f, &args])?;
                stack.push(Val::Reduce(Box::new(f), Box::new(args)));
            }
            b'b' => {
                let state = pop(&mut stack)?;
                let obj = pop(&mut stack)?;
                check_nesting([&obj, &state])?;
                stack.push(Val::Build(Box::new(obj), Box::new(state)));
            }
            b'0' => {
                pop(&mut stack)?;
            }
            other => bail!(
                "pickle opcode 0x{other:02x} at byte {} is not supported by this reader",
                r.at - 1
            ),
        }
    }
}
