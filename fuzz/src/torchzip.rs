//! Stored (uncompressed) zip archives laid out as `torch.save` writes them, for the
//! `pthpickle` target: its input is the archive's `data.pkl`, put beside storages `0`..`31`
//! of [`STORAGE_BYTES`] each, so that mutations reach the pickle machine instead of stopping
//! at the zip reader. The seeds are the `data.pkl` of real checkpoints ([`entry`]).

/// Storages `archive/data/0` .. `archive/data/{STORAGES - 1}` beside the pickle.
pub const STORAGES: usize = 32;

/// Bytes of each storage: room for the fixtures' tensors (the largest holds 108 floats).
pub const STORAGE_BYTES: usize = 1024;

/// A torch zip whose `archive/data.pkl` is `pickle`.
pub fn with_pickle(pickle: &[u8]) -> Vec<u8> {
    let storage: Vec<u8> = (0..STORAGE_BYTES).map(|i| (i % 61) as u8).collect();
    let mut entries: Vec<(String, &[u8])> = vec![("archive/data.pkl".into(), pickle)];
    for key in 0..STORAGES {
        entries.push((format!("archive/data/{key}"), &storage));
    }
    entries.push(("archive/version".into(), b"3\n"));
    write(&entries)
}

/// A zip archive of `entries`, each stored (method 0); CRCs are zero (vgloc does not check
/// them).
fn write(entries: &[(String, &[u8])]) -> Vec<u8> {
    let (mut out, mut central) = (Vec::new(), Vec::new());
    let u16s = |v: &mut Vec<u8>, xs: &[u16]| xs.iter().for_each(|x| v.extend(x.to_le_bytes()));
    for (name, data) in entries {
        let (offset, n) = (out.len() as u32, data.len() as u32);
        out.extend(b"PK\x03\x04");
        u16s(&mut out, &[20, 0, 0, 0, 0]);
        out.extend(0u32.to_le_bytes());
        out.extend(n.to_le_bytes());
        out.extend(n.to_le_bytes());
        u16s(&mut out, &[name.len() as u16, 0]);
        out.extend(name.as_bytes());
        out.extend(*data);
        central.extend(b"PK\x01\x02");
        u16s(&mut central, &[20, 20, 0, 0, 0, 0]);
        central.extend(0u32.to_le_bytes());
        central.extend(n.to_le_bytes());
        central.extend(n.to_le_bytes());
        u16s(&mut central, &[name.len() as u16, 0, 0, 0, 0]);
        central.extend(0u32.to_le_bytes());
        central.extend(offset.to_le_bytes());
        central.extend(name.as_bytes());
    }
    let (cd_at, cd_len) = (out.len() as u32, central.len() as u32);
    out.extend(central);
    out.extend(b"PK\x05\x06");
    let count = entries.len() as u16;
    u16s(&mut out, &[0, 0, count, count]);
    out.extend(cd_len.to_le_bytes());
    out.extend(cd_at.to_le_bytes());
    u16s(&mut out, &[0]);
    out
}

/// The stored entry whose name ends with `suffix` in the well-formed zip `zip` (torch's
/// own files: sizes are in the central directory, as torch writes data descriptors).
pub fn entry<'a>(zip: &'a [u8], suffix: &str) -> Option<&'a [u8]> {
    let n = |at: usize, len: usize| -> Option<usize> {
        let b = zip.get(at..at + len)?;
        Some(b.iter().rev().fold(0usize, |a, &x| (a << 8) | x as usize))
    };
    let eocd = (0..zip.len().saturating_sub(21))
        .rev()
        .find(|&i| zip[i..].starts_with(b"PK\x05\x06"))?;
    let mut p = n(eocd + 16, 4)?;
    for _ in 0..n(eocd + 10, 2)? {
        let (size, name_len) = (n(p + 20, 4)?, n(p + 28, 2)?);
        let (extra, comment, local) = (n(p + 30, 2)?, n(p + 32, 2)?, n(p + 42, 4)?);
        let name = zip.get(p + 46..p + 46 + name_len)?;
        if name.ends_with(suffix.as_bytes()) {
            let start = local + 30 + n(local + 26, 2)? + n(local + 28, 2)?;
            return zip.get(start..start + size);
        }
        p += 46 + name_len + extra + comment;
    }
    None
}
