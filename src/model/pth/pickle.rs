//! The minimal pickle VM: only what `torch.save` emits. It calls nothing: the globals a
//! pickle may name, and what each stands for, are in [`super::globals`].

use anyhow::{anyhow, bail, Context, Result};
use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

use super::elem_size;
use super::globals::{global, reduce};
use super::reader::Reader;

pub(super) const MAX_DEPTH: usize = 64;

#[derive(Debug, Clone)]
pub(super) enum Val {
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
}

#[derive(Debug)]
pub(super) struct TensorRef {
    pub(super) dtype: String,
    pub(super) key: String,
    pub(super) offset: usize,
    pub(super) shape: Vec<usize>,
    pub(super) stride: Vec<usize>,
}

impl Val {
    pub(super) fn kind(&self) -> String {
        match self {
            Val::Tuple(_) => "tuple".into(),
            Val::List(_) => "list".into(),
            Val::Dict(_) => "dict".into(),
            Val::Global(g) => format!("object of {g}"),
            other => format!("{other:?}").chars().take(40).collect(),
        }
    }
    pub(super) fn as_str(&self) -> Result<&str> {
        match self {
            Val::Str(s) => Ok(s),
            v => bail!("expected a string, found {}", v.kind()),
        }
    }
    pub(super) fn as_usize(&self) -> Result<usize> {
        match self {
            Val::Int(i) if *i >= 0 => Ok(*i as usize),
            v => bail!("expected a non-negative integer, found {}", v.kind()),
        }
    }
    pub(super) fn usizes(&self) -> Result<Vec<usize>> {
        match self {
            Val::Tuple(t) => t.iter().map(Val::as_usize).collect(),
            v => bail!("expected a tuple of sizes, found {}", v.kind()),
        }
    }
    /// Nesting depth, capped (so that a cyclic or hostile pickle cannot exhaust the stack).
    pub(super) fn depth(&self, cap: usize) -> usize {
        self.depth_memo(cap, &mut HashMap::new())
    }

    /// [`Val::depth`] remembering each shared container's answer by address: a pickle's memo
    /// lets a value hold the same list twice at every level, which a plain walk revisits
    /// 2^levels times.
    fn depth_memo(&self, cap: usize, memo: &mut HashMap<(usize, usize), usize>) -> usize {
        if cap == 0 {
            return 0;
        }
        let key = match self {
            Val::Tuple(t) => Rc::as_ptr(t) as *const u8 as usize,
            Val::List(l) => Rc::as_ptr(l) as *const u8 as usize,
            Val::Dict(d) => Rc::as_ptr(d) as *const u8 as usize,
            _ => return 1,
        };
        if let Some(&d) = memo.get(&(key, cap)) {
            return d;
        }
        let mut inner = |it: &mut dyn Iterator<Item = &Val>| {
            it.map(|v| v.depth_memo(cap - 1, memo)).max().unwrap_or(0)
        };
        let d = 1 + match self {
            Val::Tuple(t) => inner(&mut t.iter()),
            Val::List(l) => l.try_borrow().map(|l| inner(&mut l.iter())).unwrap_or(cap),
            Val::Dict(d) => d
                .try_borrow()
                .map(|d| inner(&mut d.iter().flat_map(|(k, v)| [k, v])))
                .unwrap_or(cap),
            _ => 0,
        };
        memo.insert((key, cap), d);
        d
    }
}

/// Runs one pickle up to its STOP opcode.
pub(super) fn unpickle(r: &mut Reader) -> Result<Val> {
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
pub(super) struct Vm<'r, 'a> {
    pub(super) r: &'r mut Reader<'a>,
    pub(super) stack: Vec<Val>,
    pub(super) marks: Vec<usize>,
    pub(super) memo: HashMap<usize, Val>,
    /// Position and value of the opcode being run, for error messages.
    pub(super) at: usize,
    pub(super) op: u8,
}

impl Vm<'_, '_> {
    pub(super) fn malformed(&self, what: &str) -> anyhow::Error {
        anyhow!(
            "malformed pickle: {what} at opcode 0x{:02x} (byte {})",
            self.op,
            self.at
        )
    }

    pub(super) fn pop(&mut self) -> Result<Val> {
        self.stack
            .pop()
            .ok_or_else(|| self.malformed("stack underflow"))
    }

    pub(super) fn pop_n(&mut self, n: usize) -> Result<Vec<Val>> {
        let start = self
            .stack
            .len()
            .checked_sub(n)
            .ok_or_else(|| self.malformed("stack underflow"))?;
        Ok(self.stack.split_off(start))
    }

    pub(super) fn since_mark(&mut self) -> Result<Vec<Val>> {
        let m = self.marks.pop().filter(|&m| m <= self.stack.len());
        let m = m.ok_or_else(|| self.malformed("missing MARK"))?;
        let items = self.stack.split_off(m);
        if items.iter().any(|v| v.depth(MAX_DEPTH) >= MAX_DEPTH) {
            return Err(self.malformed("nesting too deep (or cyclic)"));
        }
        Ok(items)
    }

    pub(super) fn int(&mut self, n: usize) -> Result<i64> {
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
    pub(super) fn step(&mut self) -> Result<Option<Val>> {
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
            b'X' | 0x8c | b'U' | b'T' | b'C' | b'B' => self.string()?,
            b'q' | b'r' | 0x94 => return self.memo_put().map(|_| None),
            b'h' | b'j' => self.memo_get()?,
            b'c' => {
                let (module, name) = (self.r.line()?, self.r.line()?);
                global(&module, &name).with_context(|| format!("GLOBAL at byte {}", self.at))?
            }
            0x93 => {
                let pair = self.pop_n(2)?; // module, name
                let (module, name) = (pair[0].as_str()?, pair[1].as_str()?);
                global(module, name).with_context(|| format!("STACK_GLOBAL at byte {}", self.at))?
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
            b'a' | b'e' => return self.append().map(|_| None),
            other => bail!(
                "unsupported pickle opcode 0x{other:02x} at byte {}: not a state dict, or corrupt",
                self.at
            ),
        };
        Ok(Some(v))
    }

    /// The string and bytes opcodes (`BINUNICODE`, `SHORT_BINUNICODE`, the byte strings):
    /// text as a string, bytes as opaque.
    fn string(&mut self) -> Result<Val> {
        let short = matches!(self.op, 0x8c | b'U' | b'C');
        let n = if short {
            self.r.u8()? as usize
        } else {
            self.r.u32()?
        };
        let b = self.r.take(n)?;
        Ok(if matches!(self.op, b'X' | 0x8c) {
            let s = std::str::from_utf8(b).map_err(|_| self.malformed("invalid UTF-8"))?;
            Val::Str(s.to_string())
        } else {
            Val::Opaque
        })
    }

    /// `BINPUT`, `LONG_BINPUT`, `MEMOIZE`: the top of the stack into the memo.
    fn memo_put(&mut self) -> Result<()> {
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
        Ok(())
    }

    /// `BINGET`, `LONG_BINGET`: a memo entry, which must have been written.
    fn memo_get(&mut self) -> Result<Val> {
        let idx = if self.op == b'h' {
            self.r.u8()? as usize
        } else {
            self.r.u32()?
        };
        let v = self.memo.get(&idx).cloned();
        v.ok_or_else(|| self.malformed(&format!("memo entry {idx} read before written")))
    }

    /// `APPEND`, `APPENDS`: items onto the list below them.
    fn append(&mut self) -> Result<()> {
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
        Ok(())
    }

    pub(super) fn set_items(&mut self, items: Vec<Val>) -> Result<()> {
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
    pub(super) fn persistent(&mut self, pid: &Val) -> Result<Val> {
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
