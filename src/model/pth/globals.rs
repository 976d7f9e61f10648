//! The globals a checkpoint's pickle may name, and what calling each one gives.
//!
//! `torch.load` imports whatever `module.name` a pickle's `GLOBAL` / `STACK_GLOBAL` asks for
//! and calls it, so a checkpoint can run any code (`posix.system`, `builtins.eval`). vgloc's
//! pickle machine calls nothing: it knows what each of a short list of names stands for and
//! refuses every other name when the pickle asks for it, with that name in the error. The
//! list is what real files hold (`tests/fixtures/zoo/make_torch_fixtures.py` writes them with
//! torch and Lightning): tensor and parameter rebuilds, the storage types of persistent ids,
//! and the plain containers of Lightning checkpoints.

use anyhow::{anyhow, bail, Result};
use std::rc::Rc;

use super::pickle::{TensorRef, Val};

/// What an accepted global stands for when the pickle calls it (`REDUCE` / `NEWOBJ`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Meaning {
    /// `_rebuild_tensor_v2(storage, offset, size, stride, ...)`.
    Tensor,
    /// `_rebuild_parameter(tensor, requires_grad, hooks)`: the tensor.
    Parameter,
    /// A dict (or dict subclass) filled by `SETITEMS` afterwards, or given as the argument.
    Dict,
    /// `set(list)` / `frozenset(list)`: kept as a list.
    Set,
    /// `_codecs.encode(text, 'latin1')`, how protocol 2 writes a `bytes`: kept opaque.
    Bytes,
    /// `torch.Size(tuple)`: the tuple.
    Size,
}

/// Every accepted `module.name` beside the storage types (`torch.FloatStorage`, …) and what
/// it stands for.
const ACCEPTED: [(&str, Meaning); 16] = [
    ("torch._utils._rebuild_tensor_v2", Meaning::Tensor),
    ("torch._utils._rebuild_tensor", Meaning::Tensor),
    ("torch._utils._rebuild_parameter", Meaning::Parameter),
    (
        "torch._utils._rebuild_parameter_with_state",
        Meaning::Parameter,
    ),
    ("collections.OrderedDict", Meaning::Dict),
    // A learning-rate scheduler's `milestones` (MultiStepLR) in Lightning's `lr_schedulers`.
    ("collections.Counter", Meaning::Dict),
    // Lightning's `hyper_parameters`, a dict subclass, under each of its module paths.
    (
        "lightning_fabric.utilities.data.AttributeDict",
        Meaning::Dict,
    ),
    (
        "lightning.fabric.utilities.data.AttributeDict",
        Meaning::Dict,
    ),
    (
        "pytorch_lightning.utilities.parsing.AttributeDict",
        Meaning::Dict,
    ),
    (
        "lightning.pytorch.utilities.parsing.AttributeDict",
        Meaning::Dict,
    ),
    ("builtins.set", Meaning::Set),
    ("builtins.frozenset", Meaning::Set),
    // Protocol 2 names Python 3's `builtins` as Python 2's `__builtin__`.
    ("__builtin__.set", Meaning::Set),
    ("__builtin__.frozenset", Meaning::Set),
    ("_codecs.encode", Meaning::Bytes),
    ("torch.Size", Meaning::Size),
];

/// Whether `torch.<name>` is a storage type such as `FloatStorage` (the dtype is checked
/// when a persistent id uses it, with its own error).
fn is_storage(module: &str, name: &str) -> bool {
    module == "torch"
        && name.len() > "Storage".len()
        && name.ends_with("Storage")
        && name.bytes().all(|b| b.is_ascii_alphanumeric())
}

/// The value of `GLOBAL module name`: the global when it is accepted, else the refusal
/// naming it.
pub(super) fn global(module: &str, name: &str) -> Result<Val> {
    let full = format!("{module}.{name}");
    if is_storage(module, name) || ACCEPTED.iter().any(|(n, _)| *n == full) {
        return Ok(Val::Global(full.into()));
    }
    let hint = if full.starts_with("torch._utils._rebuild") {
        ": a tensor kind vgloc does not read (quantized, sparse or a subclass?)"
    } else if module.starts_with("torch.nn") || module == "__main__" {
        ": the file holds a whole model; save model.state_dict() instead"
    } else {
        ""
    };
    bail!(
        "refused: the pickle asks for `{full}`, which is not a tensor, a storage or a plain \
         container; vgloc never runs a pickle's code{hint}"
    )
}

/// Applies the accepted global `f` to `args` (`REDUCE` or `NEWOBJ`).
pub(super) fn reduce(f: &Val, args: &Val) -> Result<Val> {
    let Val::Global(name) = f else {
        bail!("REDUCE on a {}", f.kind())
    };
    let Val::Tuple(a) = args else {
        bail!(
            "REDUCE of {name} with a {} instead of an argument tuple",
            args.kind()
        )
    };
    let meaning = ACCEPTED.iter().find(|(n, _)| **n == **name).map(|m| m.1);
    let Some(meaning) = meaning else {
        bail!("{name} is a storage type, not something a pickle calls")
    };
    Ok(match (meaning, a.as_slice()) {
        (Meaning::Tensor, [st, off, size, stride, ..]) => tensor(name, st, off, size, stride)?,
        (Meaning::Parameter, [data @ Val::Tensor(_), ..]) => data.clone(),
        (Meaning::Dict, []) => Val::Dict(Rc::default()),
        (Meaning::Dict, [d @ Val::Dict(_)]) => d.clone(),
        (Meaning::Set, []) => Val::List(Rc::default()),
        (Meaning::Set, [l @ Val::List(_)]) => l.clone(),
        (Meaning::Bytes, [Val::Str(_), ..]) => Val::Opaque,
        (Meaning::Size, [t @ Val::Tuple(_)]) => t.clone(),
        (_, a) => bail!(
            "{name} called with {} argument(s) ({}), not as torch.save writes it",
            a.len(),
            a.iter().map(Val::kind).collect::<Vec<_>>().join(", ")
        ),
    })
}

/// `_rebuild_tensor_v2`'s tensor: a view of `st` at `off` with `size` and `stride`.
fn tensor(name: &str, st: &Val, off: &Val, size: &Val, stride: &Val) -> Result<Val> {
    let Val::Storage(s) = st else {
        bail!("{name}: first argument is a {}, not a storage", st.kind())
    };
    let (shape, stride) = (size.usizes()?, stride.usizes()?);
    let offset =
        s.2.checked_add(off.as_usize()?)
            .ok_or_else(|| anyhow!("{name}: storage offset overflows"))?;
    Ok(Val::Tensor(Rc::new(TensorRef {
        dtype: s.0.clone(),
        key: s.1.clone(),
        offset,
        shape,
        stride,
    })))
}
