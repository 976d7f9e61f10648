//! NumPy `.npy` files (format 1.0 written; 1.0–3.0 read), 2-D C-order arrays of
//! little-endian `float32` (`<f4`; `<f8` is read and narrowed) or `int64` (`<i8`).

use anyhow::{bail, ensure, Context, Result};
use std::io::Write;
use std::path::Path;

const MAGIC: &[u8; 6] = b"\x93NUMPY";

/// A 2-D array read from a file.
#[derive(Debug, Clone, PartialEq)]
pub struct Array<T> {
    /// Row-major values.
    pub data: Vec<T>,
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
}

fn header(descr: &str, rows: usize, cols: usize) -> Vec<u8> {
    let dict =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({rows}, {cols}), }}");
    // Magic (6) + version (2) + length (2) + dict + padding + '\n' is a multiple of 64.
    let unpadded = 10 + dict.len() + 1;
    let pad = (64 - unpadded % 64) % 64;
    let mut h = Vec::with_capacity(unpadded + pad);
    h.extend_from_slice(MAGIC);
    h.extend_from_slice(&[1, 0]);
    h.extend_from_slice(&((dict.len() + pad + 1) as u16).to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h.extend(std::iter::repeat_n(b' ', pad));
    h.push(b'\n');
    h
}

fn write_file(
    path: &Path,
    head: Vec<u8>,
    body: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<()> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    );
    f.write_all(&head)?;
    body(&mut f)?;
    f.flush()
        .with_context(|| format!("writing {}", path.display()))
}

/// Writes `data` (`rows × cols`, row-major) as a `float32` array.
pub fn write_f32(path: &Path, data: &[f32], rows: usize, cols: usize) -> Result<()> {
    ensure!(
        data.len() == rows * cols,
        "{} values for a {rows} × {cols} array",
        data.len()
    );
    write_file(path, header("<f4", rows, cols), |w| {
        for chunk in data.chunks(8192) {
            let bytes: Vec<u8> = chunk.iter().flat_map(|v| v.to_le_bytes()).collect();
            w.write_all(&bytes)?;
        }
        Ok(())
    })
}

/// Writes `data` (`rows × cols`) as an `int64` array.
pub fn write_i64(path: &Path, data: &[i64], rows: usize, cols: usize) -> Result<()> {
    ensure!(
        data.len() == rows * cols,
        "{} values for a {rows} × {cols} array",
        data.len()
    );
    write_file(path, header("<i8", rows, cols), |w| {
        let bytes: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
        w.write_all(&bytes)
    })
}

/// Parses the header; returns (descr, rows, cols, data offset).
fn parse_header(b: &[u8]) -> Result<(String, usize, usize, usize)> {
    ensure!(
        b.len() >= 10 && &b[..6] == MAGIC,
        "not a .npy file (bad magic)"
    );
    let (len, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 => {
            ensure!(b.len() >= 12, "truncated .npy header");
            (
                u32::from_le_bytes(b[8..12].try_into().expect("4 bytes")) as usize,
                12,
            )
        }
        v => bail!(".npy format version {v} is not supported"),
    };
    let dict = b.get(start..start + len).context("truncated .npy header")?;
    let dict = std::str::from_utf8(dict).context(".npy header is not text")?;
    let value = |key: &str| -> Result<&str> {
        let at = dict
            .find(&format!("'{key}'"))
            .with_context(|| format!(".npy header has no '{key}'"))?;
        Ok(dict[at + key.len() + 2..]
            .trim_start()
            .trim_start_matches(':')
            .trim_start())
    };
    let descr = value("descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .context("bad .npy descr")?;
    ensure!(
        value("fortran_order")?.starts_with("False"),
        ".npy array is in Fortran order; save it C-contiguous"
    );
    let shape = value("shape")?;
    let shape = shape
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .context("bad .npy shape")?;
    let dims: Vec<usize> = shape
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().context("bad .npy shape"))
        .collect::<Result<_>>()?;
    let (rows, cols) = match dims[..] {
        [r, c] => (r, c),
        _ => bail!(".npy array has shape ({shape}); expected a 2-D array (rows, dim)"),
    };
    Ok((descr.to_string(), rows, cols, start + len))
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

/// The data bytes after the header at `off`: exactly `rows × cols` values of `width` bytes.
fn body(b: &[u8], off: usize, rows: usize, cols: usize, width: usize) -> Result<&[u8]> {
    let want = rows
        .checked_mul(cols)
        .and_then(|n| n.checked_mul(width))
        .with_context(|| format!("array of shape ({rows}, {cols}) is too large"))?;
    let have = b.len() - off;
    ensure!(
        have == want,
        "{have} data bytes for {rows}×{cols} values of {width} bytes"
    );
    Ok(&b[off..])
}

/// Reads a 2-D `float32` (or `float64`, narrowed) array.
pub fn read_f32(path: &Path) -> Result<Array<f32>> {
    parse_f32(&read_bytes(path)?).with_context(|| path.display().to_string())
}

/// [`read_f32`] on the file's bytes: the `.npy` parser itself, without the file system.
pub fn parse_f32(b: &[u8]) -> Result<Array<f32>> {
    let (descr, rows, cols, off) = parse_header(b)?;
    let data = match descr.as_str() {
        "<f4" => body(b, off, rows, cols, 4)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
            .collect(),
        "<f8" => body(b, off, rows, cols, 8)?
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8")) as f32)
            .collect(),
        d => bail!("dtype {d} is not float32 or float64"),
    };
    Ok(Array { data, rows, cols })
}

/// A 2-D `float32` `.npy` file read a few rows at a time, never whole: what
/// `bench index --stream-rows` builds a 10 M-row index from without a second copy.
#[derive(Debug)]
pub struct F32Rows {
    file: std::fs::File,
    offset: u64,
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
}

impl F32Rows {
    /// Opens `path` and parses its header (`<f4` only: narrowing `<f8` needs the whole file).
    pub fn open(path: &Path) -> Result<Self> {
        use std::io::Read;
        let ctx = || format!("reading {}", path.display());
        let mut file = std::fs::File::open(path).with_context(ctx)?;
        // Headers are padded to 64 bytes and rarely longer than a few hundred.
        let mut head = Vec::new();
        (&mut file)
            .take(1 << 16)
            .read_to_end(&mut head)
            .with_context(ctx)?;
        let (descr, rows, cols, off) = parse_header(&head).with_context(ctx)?;
        ensure!(
            descr == "<f4",
            "{}: dtype {descr} is not float32",
            path.display()
        );
        let want = rows
            .checked_mul(cols)
            .and_then(|v| v.checked_mul(4)?.checked_add(off))
            .with_context(|| format!("array of shape ({rows}, {cols}) is too large"))?
            as u64;
        let have = file.metadata().with_context(ctx)?.len();
        ensure!(
            have == want,
            "{}: {have} bytes, expected {want}",
            path.display()
        );
        Ok(F32Rows {
            file,
            offset: off as u64,
            rows,
            cols,
        })
    }

    /// Rows `start..start + count`, row-major.
    pub fn read(&self, start: usize, count: usize) -> Result<Vec<f32>> {
        use std::os::unix::fs::FileExt;
        ensure!(
            start + count <= self.rows,
            "rows {start}+{count} past {}",
            self.rows
        );
        let mut b = vec![0u8; count * self.cols * 4];
        let at = self.offset + (start * self.cols * 4) as u64;
        self.file.read_exact_at(&mut b, at)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4")))
            .collect())
    }

    /// The given rows, in the given order.
    pub fn pick(&self, rows: &[usize]) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(rows.len() * self.cols);
        for &r in rows {
            out.extend(self.read(r, 1)?);
        }
        Ok(out)
    }
}

/// Reads a 2-D `int64` array.
pub fn read_i64(path: &Path) -> Result<Array<i64>> {
    parse_i64(&read_bytes(path)?).with_context(|| path.display().to_string())
}

/// [`read_i64`] on the file's bytes.
pub fn parse_i64(b: &[u8]) -> Result<Array<i64>> {
    let (descr, rows, cols, off) = parse_header(b)?;
    ensure!(descr == "<i8", "dtype {descr} is not int64");
    let data = body(b, off, rows, cols, 8)?
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().expect("8")))
        .collect();
    Ok(Array { data, rows, cols })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_header_is_aligned() {
        let dir = std::env::temp_dir().join(format!("vgloc-npy-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let data: Vec<f32> = (0..12).map(|i| i as f32 * 0.5).collect();
        write_f32(&p, &data, 3, 4).unwrap();
        let raw = std::fs::read(&p).unwrap();
        assert_eq!((raw.len() - 48) % 64, 0);
        assert_eq!(
            raw[10 + u16::from_le_bytes([raw[8], raw[9]]) as usize - 1],
            b'\n'
        );
        assert_eq!(
            read_f32(&p).unwrap(),
            Array {
                data,
                rows: 3,
                cols: 4
            }
        );
        let q = dir.join("b.npy");
        write_i64(&q, &[1, -2, 3, 4], 2, 2).unwrap();
        assert_eq!(read_i64(&q).unwrap().data, vec![1, -2, 3, 4]);
        assert!(read_f32(&q).unwrap_err().to_string().contains("int64") || read_f32(&q).is_err());
        std::fs::write(&q, &raw[..raw.len() - 4]).unwrap();
        assert!(read_f32(&q).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_shape_whose_size_overflows_is_refused() {
        // rows × cols wrapped to 0 in release builds, so a header of (2^32, 2^32) with no data
        // was read as an "array" of 2^64 values holding none.
        let mut b = header("<f4", 1 << 32, 1 << 32);
        assert!(parse_f32(&b).unwrap_err().to_string().contains("too large"));
        b[..].copy_from_slice(&header("<i8", 1 << 32, 1 << 32));
        assert!(parse_i64(&b).unwrap_err().to_string().contains("too large"));
        let ok = [header("<f4", 1, 2), 1f32.to_le_bytes().repeat(2)].concat();
        assert_eq!(parse_f32(&ok).unwrap().data, vec![1.0, 1.0]);
    }

    #[test]
    fn rows_read_from_the_file_are_the_rows_of_the_whole_array() {
        let dir = std::env::temp_dir().join(format!("vgloc-npy-rows-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("a.npy");
        let data: Vec<f32> = (0..40).map(|i| i as f32 - 7.25).collect();
        write_f32(&p, &data, 10, 4).unwrap();
        let f = F32Rows::open(&p).unwrap();
        assert_eq!((f.rows, f.cols), (10, 4));
        assert_eq!(f.read(0, 10).unwrap(), data);
        assert_eq!(f.read(3, 2).unwrap(), data[12..20]);
        let picked = [&data[36..40], &data[4..8]].concat();
        assert_eq!(f.pick(&[9, 1]).unwrap(), picked);
        assert!(f.read(9, 2).is_err());
        // A truncated file is refused at open, not at the last read.
        let raw = std::fs::read(&p).unwrap();
        std::fs::write(&p, &raw[..raw.len() - 4]).unwrap();
        assert!(F32Rows::open(&p).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
