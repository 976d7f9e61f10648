//! The zip layout of PyTorch ≥ 1.6: `*/data.pkl` + `*/data/<key>`, stored uncompressed.

use super::pickle::unpickle;
use super::reader::Reader;
use super::{to_state_dict, StateDict};
use anyhow::{anyhow, bail, Context, Result};
use std::collections::HashMap;

pub(super) fn parse_zip_checkpoint(bytes: &[u8]) -> Result<StateDict> {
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
    to_state_dict(&main, &lookup, bytes.len())
}

/// Reads a little-endian integer of `n` bytes at `at`; 8-byte values must lie within the file.
pub(super) fn le(b: &[u8], at: usize, n: usize) -> Result<usize> {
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

pub(super) struct ZipEntry {
    pub(super) name: String,
    pub(super) method: usize,
    pub(super) data: std::ops::Range<usize>,
}

/// The entries of a zip archive from its central directory (zip64 aware).
pub(super) fn zip_entries(b: &[u8]) -> Result<Vec<ZipEntry>> {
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
