//! The ground truth `.npy`: its header and the pickle of the object array, read without
//! Python.

use super::pickle::{unpickle, Val};
use anyhow::{bail, ensure, Context, Result};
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
