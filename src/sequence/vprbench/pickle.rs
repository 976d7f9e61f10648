//! The small pickle machine that reads `np.save`'s object arrays: the opcodes numpy and
//! Python lists and ints use (protocols 2–4), with the nesting and the memo's copies
//! bounded so that a hostile file is an error, not a stack overflow or an allocation storm.

use anyhow::{bail, ensure, Context, Result};
use std::collections::BTreeMap;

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
    let mut m = Machine {
        stack: Vec::new(),
        memo: BTreeMap::new(),
        // The memo copies values (PUT and GET): doubling a list by GETs 30 times would
        // take 2^30 values from 200 bytes, so copies are paid from a budget proportional
        // to the input.
        copy_budget: b.len().saturating_mul(16).saturating_add(1 << 20),
    };
    loop {
        let op = r.u8()?;
        if op == b'.' {
            return m.pop();
        }
        match literal(op, &mut r)? {
            Some(v) => m.stack.push(v),
            None => m.step(op, &mut r)?,
        }
    }
}

/// The value of an opcode that only reads its argument and pushes one value (a mark, a
/// number, a string, a global, an empty container); `None` for any other opcode.
fn literal(op: u8, r: &mut Reader) -> Result<Option<Val>> {
    Ok(Some(match op {
        b'(' => Val::Mark,
        b'N' => Val::None,
        0x88 => Val::Bool(true),
        0x89 => Val::Bool(false),
        b'K' => Val::Int(r.u8()? as i64),
        b'M' => Val::Int(u16::from_le_bytes(r.take(2)?.try_into().expect("2")) as i64),
        b'J' => Val::Int(r.u32()? as i32 as i64),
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
            Val::Int(v)
        }
        b'G' => Val::Float(f64::from_be_bytes(r.take(8)?.try_into().expect("8"))),
        b'U' | b'C' => {
            let n = r.u8()? as usize;
            Val::Bytes(r.take(n)?.to_vec())
        }
        b'T' | b'B' => {
            let n = r.u32()? as usize;
            Val::Bytes(r.take(n)?.to_vec())
        }
        0x8c => {
            let n = r.u8()? as usize;
            Val::Str(String::from_utf8_lossy(r.take(n)?).into_owned())
        }
        b'X' => {
            let n = r.u32()? as usize;
            Val::Str(String::from_utf8_lossy(r.take(n)?).into_owned())
        }
        b'c' => {
            let module = r.line()?;
            let name = r.line()?;
            Val::Global(module, name)
        }
        b')' => Val::Tuple(Vec::new()),
        b']' => Val::List(Vec::new()),
        b'}' => Val::Dict(Vec::new()),
        _ => return Ok(None),
    }))
}

/// The pickle machine's state: the stack, the memo and what is left of the copy budget.
struct Machine {
    stack: Vec<Val>,
    memo: BTreeMap<u32, Val>,
    copy_budget: usize,
}

impl Machine {
    fn pop(&mut self) -> Result<Val> {
        self.stack.pop().context("pickle stack underflow")
    }

    fn pop_mark(&mut self) -> Result<Vec<Val>> {
        let m = self
            .stack
            .iter()
            .rposition(|v| *v == Val::Mark)
            .context("pickle MARK missing")?;
        let items = self.stack.split_off(m + 1);
        self.stack.pop();
        Ok(items)
    }

    /// A copy of `v` for the memo, paid from the budget.
    fn copy(budget: &mut usize, v: &Val) -> Result<Val> {
        let n = nodes(v);
        ensure!(
            n <= *budget,
            "the pickle's memo copies more values than its size allows"
        );
        *budget -= n;
        Ok(v.clone())
    }

    /// PUT: the top of the stack into memo slot `i`.
    fn put(&mut self, i: u32) -> Result<()> {
        let top = self.stack.last().context("memo of empty stack")?;
        let v = Self::copy(&mut self.copy_budget, top)?;
        self.memo.insert(i, v);
        Ok(())
    }

    /// GET: memo slot `i` onto the stack.
    fn get(&mut self, i: u32) -> Result<()> {
        let v = self.memo.get(&i).context("unknown memo key")?;
        let v = Self::copy(&mut self.copy_budget, v)?;
        self.stack.push(v);
        Ok(())
    }

    /// APPEND(S): `items` onto the list at the top of the stack.
    fn extend(&mut self, items: Vec<Val>, what: &str) -> Result<()> {
        let target = self
            .stack
            .last_mut()
            .with_context(|| format!("{what} on empty stack"))?;
        check_nesting(&items)?;
        match target {
            Val::List(xs) => {
                xs.extend(items);
                Ok(())
            }
            other => bail!("APPEND to a non-list {other:?}"),
        }
    }

    /// SETITEM(S): key-value pairs into the dict at the top of the stack.
    fn set_items(&mut self, items: Vec<Val>) -> Result<()> {
        check_nesting(&items)?;
        match self.stack.last_mut() {
            Some(Val::Dict(d)) => {
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
                Ok(())
            }
            other => bail!("SETITEM on a non-dict {other:?}"),
        }
    }

    /// Every opcode but STOP and the [`literal`] ones.
    fn step(&mut self, op: u8, r: &mut Reader) -> Result<()> {
        match op {
            0x80 => {
                r.u8()?;
            } // PROTO
            0x95 => {
                r.take(8)?;
            } // FRAME
            0x93 => {
                let name = self.pop()?;
                let module = self.pop()?;
                match (module, name) {
                    (Val::Str(m), Val::Str(n)) => self.stack.push(Val::Global(m, n)),
                    other => bail!("STACK_GLOBAL on {other:?}"),
                }
            }
            b'q' => self.put(r.u8()? as u32)?,
            b'r' => self.put(r.u32()?)?,
            0x94 => self.put(self.memo.len() as u32)?,
            b'h' => self.get(r.u8()? as u32)?,
            b'j' => self.get(r.u32()?)?,
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                ensure!(self.stack.len() >= n, "pickle stack underflow");
                let items = self.stack.split_off(self.stack.len() - n);
                check_nesting(&items)?;
                self.stack.push(Val::Tuple(items));
            }
            b't' => {
                let items = self.pop_mark()?;
                check_nesting(&items)?;
                self.stack.push(Val::Tuple(items));
            }
            b'l' => {
                let items = self.pop_mark()?;
                check_nesting(&items)?;
                self.stack.push(Val::List(items));
            }
            b'a' => {
                let v = self.pop()?;
                self.extend(vec![v], "APPEND")?;
            }
            b'e' => {
                let items = self.pop_mark()?;
                self.extend(items, "APPENDS")?;
            }
            b's' => {
                let v = self.pop()?;
                let k = self.pop()?;
                self.set_items(vec![k, v])?;
            }
            b'u' => {
                let items = self.pop_mark()?;
                self.set_items(items)?;
            }
            b'R' | 0x81 => {
                let args = self.pop()?;
                let f = self.pop()?;
                check_nesting([&f, &args])?;
                self.stack.push(Val::Reduce(Box::new(f), Box::new(args)));
            }
            b'b' => {
                let state = self.pop()?;
                let obj = self.pop()?;
                check_nesting([&obj, &state])?;
                self.stack.push(Val::Build(Box::new(obj), Box::new(state)));
            }
            b'0' => {
                self.pop()?;
            }
            other => bail!(
                "pickle opcode 0x{other:02x} at byte {} is not supported by this reader",
                r.at - 1
            ),
        }
        Ok(())
    }
}
