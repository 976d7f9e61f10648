//! Binary sections of the database file: length-prefixed little-endian arrays, written
//! through a SHA-256 hasher and read back with bounds and consistency checks.

use super::ann::{Index, List, Shard};
use super::coarse::Coarse;
use super::hnsw::Hnsw;
use super::pq::ProductQuantizer;
use super::{IndexSpec, Metric};
use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::io::Write;

/// What the JSON header says about the index; the arrays follow in the binary body.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct IndexHeader {
    /// Factory string.
    pub spec: String,
    /// Number of shards.
    pub shards: usize,
    /// Number of vectors.
    pub ntotal: usize,
    /// Seed used for training and HNSW levels (kept so that adds draw fresh levels).
    pub seed: u64,
    /// HNSW `efConstruction` (0 for other types).
    pub ef_construction: usize,
}

/// A writer that hashes everything it writes.
pub struct Out<W: Write> {
    w: W,
    hash: Sha256,
    buf: Vec<u8>,
}

impl<W: Write> Out<W> {
    /// Wraps `w`.
    pub fn new(w: W) -> Self {
        Out {
            w,
            hash: Sha256::new(),
            buf: Vec::with_capacity(1 << 16),
        }
    }
    /// Raw bytes.
    pub fn bytes(&mut self, b: &[u8]) -> std::io::Result<()> {
        self.hash.update(b);
        self.w.write_all(b)
    }
    /// A little-endian u64.
    pub fn u64(&mut self, v: u64) -> std::io::Result<()> {
        self.bytes(&v.to_le_bytes())
    }
    fn chunks<T: Copy, const N: usize>(
        &mut self,
        len: usize,
        parts: &mut dyn Iterator<Item = &[T]>,
        enc: fn(T) -> [u8; N],
    ) -> std::io::Result<()> {
        self.u64(len as u64)?;
        let mut written = 0;
        for part in parts {
            for chunk in part.chunks(8192) {
                let mut buf = std::mem::take(&mut self.buf);
                buf.clear();
                chunk.iter().for_each(|&v| buf.extend_from_slice(&enc(v)));
                self.bytes(&buf)?;
                self.buf = buf;
            }
            written += part.len();
        }
        debug_assert_eq!(written, len);
        Ok(())
    }
    fn f32s(&mut self, v: &[f32]) -> std::io::Result<()> {
        self.chunks(v.len(), &mut std::iter::once(v), f32::to_le_bytes)
    }
    fn u32s(&mut self, v: &[u32]) -> std::io::Result<()> {
        self.chunks(v.len(), &mut std::iter::once(v), u32::to_le_bytes)
    }
    fn u8s(&mut self, v: &[u8]) -> std::io::Result<()> {
        self.u64(v.len() as u64)?;
        self.bytes(v)
    }
    /// Finishes: appends the SHA-256 of everything written and returns the writer.
    pub fn finish(mut self) -> std::io::Result<W> {
        let digest = self.hash.finalize_reset();
        self.w.write_all(&digest)?;
        Ok(self.w)
    }
}

/// A cursor over the verified body of a file.
pub struct In<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> In<'a> {
    /// Reads `b` from the start.
    pub fn new(b: &'a [u8]) -> Self {
        In { b, pos: 0 }
    }
    /// The next `n` bytes.
    pub fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.b.len());
        let end = end.with_context(|| format!("{what}: the file ends too early"))?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    /// A little-endian u64.
    pub fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8, what)?.try_into().expect("8 bytes"),
        ))
    }
    fn array<T, const N: usize>(&mut self, what: &str, dec: fn([u8; N]) -> T) -> Result<Vec<T>> {
        let len = self.u64(what)? as usize;
        let bytes = self.take(len.checked_mul(N).context("array length overflows")?, what)?;
        Ok(bytes
            .chunks_exact(N)
            .map(|c| dec(c.try_into().expect("N bytes")))
            .collect())
    }
    fn f32s(&mut self, what: &str) -> Result<Vec<f32>> {
        self.array(what, f32::from_le_bytes)
    }
    fn u32s(&mut self, what: &str) -> Result<Vec<u32>> {
        self.array(what, u32::from_le_bytes)
    }
    fn u8s(&mut self, what: &str) -> Result<Vec<u8>> {
        self.array(what, |b: [u8; 1]| b[0])
    }
    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.b.len() - self.pos
    }
}

/// The header of `ix`.
pub fn header(ix: &Index) -> IndexHeader {
    let ef_construction = ix.shards.iter().find_map(|s| match s {
        Shard::Hnsw { graph, .. } => Some(graph.ef_construction),
        _ => None,
    });
    IndexHeader {
        spec: ix.spec.to_string(),
        shards: ix.shards.len(),
        ntotal: ix.ntotal,
        seed: ix.seed,
        ef_construction: ef_construction.unwrap_or(0),
    }
}

/// Writes the arrays of `ix` (the header goes in the JSON part).
pub fn write_index<W: Write>(ix: &Index, o: &mut Out<W>) -> std::io::Result<()> {
    match &ix.coarse {
        Some(Coarse::Ivf { centroids, .. }) => o.f32s(centroids)?,
        Some(Coarse::Imi { halves, .. }) => {
            o.f32s(&halves[0])?;
            o.f32s(&halves[1])?;
        }
        None => {}
    }
    if let Some(pq) = &ix.pq {
        o.f32s(&pq.centroids)?;
    }
    for shard in &ix.shards {
        match shard {
            Shard::Flat { data, .. } => o.f32s(data)?,
            Shard::Pq { codes } => o.u8s(codes)?,
            Shard::IvfFlat(ls) => write_lists(o, ls, |o, n, it| o.chunks(n, it, f32::to_le_bytes))?,
            Shard::IvfPq(ls) => write_lists(o, ls, |o, n, it| o.chunks(n, it, |b: u8| [b]))?,
            Shard::Hnsw { data, graph } => {
                o.f32s(data)?;
                o.u8s(&graph.levels)?;
                let (l0, up) = graph.raw_links();
                o.u32s(&l0)?;
                o.u32s(&up)?;
                o.u64(graph.entry as u64)?;
            }
        }
    }
    Ok(())
}

type ChunkFn<W, T> = fn(&mut Out<W>, usize, &mut dyn Iterator<Item = &[T]>) -> std::io::Result<()>;

fn write_lists<W: Write, T>(
    o: &mut Out<W>,
    ls: &[List<T>],
    data: ChunkFn<W, T>,
) -> std::io::Result<()> {
    let sizes: Vec<u32> = ls.iter().map(|l| l.ids.len() as u32).collect();
    o.u32s(&sizes)?;
    let total = sizes.iter().map(|&s| s as usize).sum();
    o.chunks(total, &mut ls.iter().map(|l| &l.ids[..]), u32::to_le_bytes)?;
    data(
        o,
        ls.iter().map(|l| l.data.len()).sum(),
        &mut ls.iter().map(|l| &l.data[..]),
    )
}

/// Reads an index written by [`write_index`], checking every size against the header.
pub fn read_index(h: &IndexHeader, dim: usize, metric: Metric, r: &mut In<'_>) -> Result<Index> {
    let spec: IndexSpec = h.spec.parse().context("index header")?;
    ensure!(h.shards >= 1, "index header: 0 shards");
    let coarse = match spec {
        IndexSpec::IvfFlat { nlist } | IndexSpec::IvfPq { nlist, .. } => {
            let c = r.f32s("IVF centroids")?;
            ensure!(
                c.len() == nlist * dim,
                "IVF centroids: {} values for {nlist} × {dim}",
                c.len()
            );
            Some(Coarse::ivf(dim, c))
        }
        IndexSpec::ImiPq { bits, .. } => {
            let (a, b) = (r.f32s("IMI centroids")?, r.f32s("IMI centroids")?);
            let want = (1usize << bits) * (dim / 2);
            ensure!(
                a.len() == want && b.len() == want,
                "IMI centroids have the wrong size"
            );
            Some(Coarse::imi(dim, bits, [a, b]))
        }
        _ => None,
    };
    let pq = match spec.pq_m() {
        Some(m) => Some(ProductQuantizer::from_centroids(
            dim,
            m,
            r.f32s("PQ centroids")?,
        )?),
        None => None,
    };
    let mut ix = Index::from_parts(spec, metric, dim, h.seed, coarse, pq, h.shards)?;
    let m = spec.pq_m().unwrap_or(0);
    let nlist = spec.nlist().unwrap_or(0);
    for (si, shard) in ix.shards.iter_mut().enumerate() {
        let rows = (h.ntotal + h.shards - 1 - si) / h.shards;
        let what = format!("shard {si}");
        match shard {
            Shard::Flat { data, norms } => {
                *data = r.f32s(&what)?;
                ensure!(
                    data.len() == rows * dim,
                    "{what}: {} values for {rows} vectors",
                    data.len()
                );
                if metric == Metric::L2 {
                    *norms = super::exact::row_norms(data, dim);
                }
            }
            Shard::Pq { codes } => {
                *codes = r.u8s(&what)?;
                ensure!(
                    codes.len() == rows * m,
                    "{what}: {} code bytes for {rows} vectors",
                    codes.len()
                );
            }
            Shard::IvfFlat(ls) => *ls = read_lists(r, &what, nlist, rows, dim, |r, w| r.f32s(w))?,
            Shard::IvfPq(ls) => *ls = read_lists(r, &what, nlist, rows, m, |r, w| r.u8s(w))?,
            Shard::Hnsw { data, graph } => {
                *data = r.f32s(&what)?;
                ensure!(
                    data.len() == rows * dim,
                    "{what}: {} values for {rows} vectors",
                    data.len()
                );
                let levels = r.u8s(&what)?;
                ensure!(
                    levels.len() == rows,
                    "{what}: {} graph levels for {rows} vectors",
                    levels.len()
                );
                let (l0, up) = (r.u32s(&what)?, r.u32s(&what)?);
                let entry = u32::try_from(r.u64(&what)?).context("HNSW entry point")?;
                let m = graph.m;
                *graph = Hnsw::from_parts(m, h.ef_construction.max(1), levels, l0, up, entry)
                    .with_context(|| what.clone())?;
            }
        }
    }
    ix.ntotal = h.ntotal;
    Ok(ix)
}

fn read_lists<T: Clone>(
    r: &mut In<'_>,
    what: &str,
    nlist: usize,
    rows: usize,
    width: usize,
    data: fn(&mut In<'_>, &str) -> Result<Vec<T>>,
) -> Result<Vec<List<T>>> {
    let sizes = r.u32s(what)?;
    ensure!(
        sizes.len() == nlist,
        "{what}: {} list sizes for {nlist} lists",
        sizes.len()
    );
    let ids = r.u32s(what)?;
    let total: usize = sizes.iter().map(|&s| s as usize).sum();
    ensure!(
        total == rows && ids.len() == rows,
        "{what}: the lists hold {total} entries for {rows} vectors"
    );
    let mut seen = vec![false; rows];
    for &i in &ids {
        match seen.get_mut(i as usize) {
            Some(s) if !*s => *s = true,
            _ => bail!("{what}: list id {i} is repeated or out of range"),
        }
    }
    let flat = data(r, what)?;
    ensure!(
        flat.len() == rows * width,
        "{what}: list data has the wrong size"
    );
    let mut out = Vec::with_capacity(nlist);
    let mut at = 0usize;
    for &s in &sizes {
        let s = s as usize;
        out.push(List {
            ids: ids[at..at + s].to_vec(),
            data: flat[at * width..(at + s) * width].to_vec(),
        });
        at += s;
    }
    debug_assert_eq!(at, rows);
    Ok(out)
}
