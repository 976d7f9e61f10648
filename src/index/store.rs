//! The database file: everything needed to answer a query later — the pipeline that made
//! the descriptors (model hash, aggregator state, PCA), the image metadata and the index
//! structures (vectors or PQ codes, centroids, inverted lists, graphs) — versioned,
//! checksummed and written atomically.
//!
//! Layout (version 2): `MAGIC` (8 bytes) · format version (u32 LE) · header length (u64 LE)
//! · header JSON `{"meta": DbMeta, "index": IndexHeader}` · the index arrays (each a u64 LE
//! element count and little-endian elements, in the order of `codec::write_index`) ·
//! SHA-256 of all bytes before it. Version 1 files (a Flat database: header JSON `DbMeta`,
//! count, `n × dim` f32) are still read.
//!
//! Loading reads the file in one go and checks the digest before parsing anything. It is not
//! memory-mapped: the digest has to read every byte anyway, the arrays are rebuilt into
//! per-list vectors and atomics (HNSW), and a mapping would need a new dependency plus care
//! about the file changing under a running server.

use super::atomic::write_atomically;
use super::codec::{header, read_index, write_index, In, IndexHeader, Out};
use super::{Index, IndexOptions, Metric, Neighbor, SearchParams};
use crate::dataset::{check_same_zone, ImageRecord};
use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::Path;

const MAGIC: &[u8; 8] = b"VGLOCDB\n";
/// Format version written by this build.
pub const FORMAT_VERSION: u32 = 2;
/// The older version this build still reads.
const READS_V1: u32 = 1;

/// The pipeline that made the descriptors, kept as the JSON the query layer wrote: this
/// layer stores and compares it but never reads inside, so that the arrows point downward
/// (`crate::query::PipelineConfig` decodes it).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(transparent)]
pub struct PipelineBlob(Box<serde_json::value::RawValue>);

impl PipelineBlob {
    /// Wraps a JSON text (refused when it is not JSON).
    pub fn from_json(json: String) -> Result<Self> {
        Ok(PipelineBlob(
            serde_json::value::RawValue::from_string(json).context("pipeline JSON")?,
        ))
    }

    /// The JSON text.
    pub fn json(&self) -> &str {
        self.0.get()
    }

    /// SHA-256 (hex) of the JSON text: equal pipelines written by the same code compare
    /// equal, which is how an engine's collection is matched against a model.
    pub fn sha256(&self) -> String {
        Sha256::digest(self.json().as_bytes())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect()
    }
}

/// The metadata part of the JSON header.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DbMeta {
    /// vgloc version that wrote the file.
    pub vgloc_version: String,
    /// How descriptors were made; queries must be described the same way.
    pub pipeline: PipelineBlob,
    /// Similarity used for search.
    pub metric: Metric,
    /// Descriptor dimension.
    pub dim: usize,
    /// One record per descriptor row, in row order.
    pub records: Vec<ImageRecord>,
}

#[derive(Serialize)]
struct HeaderOut<'a> {
    meta: &'a DbMeta,
    index: IndexHeader,
}

#[derive(Deserialize)]
struct HeaderIn {
    meta: DbMeta,
    index: IndexHeader,
}

/// A descriptor database held in RAM: metadata plus a searchable [`Index`].
#[derive(Debug, Clone)]
pub struct Database {
    /// Header: pipeline, metric, metadata.
    pub meta: DbMeta,
    index: Index,
}

impl Database {
    /// A Flat (exact) database, checking that descriptors and records agree.
    pub fn new(meta: DbMeta, descriptors: Vec<f32>) -> Result<Self> {
        Self::build(meta, descriptors, &IndexOptions::default())
    }

    /// A database with the index `opts` describes, trained on and filled with `descriptors`.
    pub fn build(meta: DbMeta, descriptors: Vec<f32>, opts: &IndexOptions) -> Result<Self> {
        ensure!(meta.dim > 0, "descriptor dimension is 0");
        ensure!(
            descriptors.len() == meta.records.len() * meta.dim,
            "{} descriptor values for {} images of dimension {}",
            descriptors.len(),
            meta.records.len(),
            meta.dim
        );
        ensure!(
            descriptors.iter().all(|v| v.is_finite()),
            "descriptors contain NaN or inf"
        );
        let index = Index::build(meta.dim, meta.metric, descriptors, opts)?;
        Ok(Database { meta, index })
    }

    /// The same images under another index (trained on the current vectors; for a PQ
    /// source these are reconstructions, so rebuild from images for full fidelity).
    pub fn with_index(self, opts: &IndexOptions) -> Result<Self> {
        let Database { meta, index } = self;
        let data = index.into_vectors();
        Self::build(meta, data, opts)
    }

    /// Number of database images.
    pub fn len(&self) -> usize {
        self.meta.records.len()
    }

    /// True when the database holds no image.
    pub fn is_empty(&self) -> bool {
        self.meta.records.is_empty()
    }

    /// Bytes held in RAM by the search structures (vectors or codes, ids, centroids,
    /// graphs, tables); the metadata records are not counted.
    pub fn memory_bytes(&self) -> usize {
        self.index.memory_bytes()
    }

    /// The index spec, e.g. `IVF1024,PQ32` (for `/v1/info`; shards: [`Database::shards`]).
    pub fn index_type(&self) -> String {
        self.index.spec().to_string()
    }

    /// Number of shards searched in parallel.
    pub fn shards(&self) -> usize {
        self.index.num_shards()
    }

    /// The index.
    pub fn index(&self) -> &Index {
        &self.index
    }

    /// All descriptors in record order: exact for Flat, IVF-Flat and HNSW, PQ
    /// reconstructions otherwise (see [`super::IndexSpec::stores_raw`]).
    pub fn descriptors(&self) -> Vec<f32> {
        self.index.reconstruct_all()
    }

    /// True when [`Database::descriptors`] returns the original vectors.
    pub fn descriptors_exact(&self) -> bool {
        self.index.spec().stores_raw()
    }

    /// The `k` nearest images of each of the `queries` (`nq × dim`), default knobs.
    pub fn search(&self, queries: &[f32], k: usize) -> Result<Vec<Vec<Neighbor>>> {
        self.search_with(queries, k, &SearchParams::default())
    }

    /// The `k` nearest images of each query with explicit `nprobe` / `ef_search`.
    pub fn search_with(
        &self,
        queries: &[f32],
        k: usize,
        params: &SearchParams,
    ) -> Result<Vec<Vec<Neighbor>>> {
        ensure!(
            queries.len().is_multiple_of(self.meta.dim),
            "query descriptors of {} values do not fit dimension {}",
            queries.len(),
            self.meta.dim
        );
        self.index.search(queries, k, params)
    }

    /// Adds images without retraining: `descriptors` (`records.len() × dim`, made by this
    /// database's pipeline) are encoded with the trained quantizers / linked into the graph.
    /// They get ids `len()..`; nothing changes when an error is returned.
    pub fn add(&mut self, records: Vec<ImageRecord>, descriptors: &[f32]) -> Result<()> {
        ensure!(
            descriptors.len() == records.len() * self.meta.dim,
            "{} descriptor values for {} images of dimension {}",
            descriptors.len(),
            records.len(),
            self.meta.dim
        );
        check_same_zone(self.meta.records.iter().chain(&records))?;
        self.index.add(descriptors)?;
        self.meta.records.extend(records);
        Ok(())
    }

    /// Writes the file crash-safely ([`write_atomically`]: temporary file, fsync, rename,
    /// fsync of the folder; the old file's permissions are kept).
    pub fn save(&self, path: &Path) -> Result<()> {
        write_atomically(path, |w| {
            let json = serde_json::to_vec(&HeaderOut {
                meta: &self.meta,
                index: header(&self.index),
            })?;
            let mut o = Out::new(w);
            o.bytes(MAGIC)?;
            o.bytes(&FORMAT_VERSION.to_le_bytes())?;
            o.u64(json.len() as u64)?;
            o.bytes(&json)?;
            write_index(&self.index, &mut o)?;
            o.finish()?;
            Ok(())
        })
        .with_context(|| format!("writing database {}", path.display()))
    }

    /// Reads and verifies a database file.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(path).with_context(|| format!("reading database {}", path.display()))?;
        let db =
            Self::from_bytes(&bytes).with_context(|| format!("database {}", path.display()))?;
        let rows = db.meta.records.iter().enumerate();
        crate::dataset::warn_bad_rows(
            &path.display().to_string(),
            rows.map(|(i, r)| (i as u64, r)),
        );
        Ok(db)
    }

    /// [`Self::load`] on the file's bytes: checks magic, version and checksum, then parses
    /// the header and the index, refusing (never panicking on) anything inconsistent.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        if bytes.len() < 8 || &bytes[..8] != MAGIC {
            bail!("not a vgloc database (bad magic)");
        }
        ensure!(bytes.len() >= 8 + 4 + 8 + 32, "file is truncated");
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if version != FORMAT_VERSION && version != READS_V1 {
            bail!("format version {version} is not supported by this build (reads {READS_V1} and {FORMAT_VERSION}); rebuild the database with `vgloc index`");
        }
        let (body, digest) = bytes.split_at(bytes.len() - 32);
        if Sha256::digest(body).as_slice() != digest {
            bail!("checksum mismatch: the file is corrupt or truncated");
        }
        let mut r = In::new(body);
        r.take(12, "preamble")?;
        let header_len = r.u64("header length")? as usize;
        let json = r.take(
            header_len,
            "header (its length points past the end of the file)",
        )?;
        let db = if version == READS_V1 {
            let meta: DbMeta = serde_json::from_slice(json).context("parsing the header")?;
            let count = r.u64("descriptor count")? as usize;
            let data = r.take(
                count.checked_mul(4).context("descriptor count overflows")?,
                "descriptor block",
            )?;
            let desc = data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
                .collect();
            Database::new(meta, desc)?
        } else {
            let h: HeaderIn = serde_json::from_slice(json).context("parsing the header")?;
            ensure!(
                h.index.ntotal == h.meta.records.len(),
                "the index holds {} vectors for {} records",
                h.index.ntotal,
                h.meta.records.len()
            );
            ensure!(h.meta.dim > 0, "descriptor dimension is 0");
            let index = read_index(&h.index, h.meta.dim, h.meta.metric, &mut r)?;
            Database {
                meta: h.meta,
                index,
            }
        };
        ensure!(
            r.remaining() == 0,
            "{} unexpected bytes after the index",
            r.remaining()
        );
        Ok(db)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::GeoTag;

    fn sample_db() -> Database {
        let pipeline =
            PipelineBlob::from_json(r#"{"model":"opaque to the index"}"#.into()).unwrap();
        let records = [
            "@500001@2@33@T@@@.jpg",
            "@500003@4@33@T@@@.jpg",
            "@500005@6@33@T@@@.jpg",
        ]
        .iter()
        .map(|n| ImageRecord {
            path: n.into(),
            tag: GeoTag::parse_file_name(n).unwrap(),
        })
        .collect();
        let meta = DbMeta {
            vgloc_version: "t".into(),
            pipeline,
            metric: Metric::InnerProduct,
            dim: 2,
            records,
        };
        Database::new(meta, vec![1.0, 0.0, 0.0, 1.0, 0.6, 0.8]).unwrap()
    }

    #[test]
    fn round_trips_and_searches() {
        let path = std::env::temp_dir().join(format!("vgloc-store-{}.vgdb", std::process::id()));
        let db = sample_db();
        db.save(&path).unwrap();
        let back = Database::load(&path).unwrap();
        assert_eq!(back.descriptors(), db.descriptors());
        assert_eq!(back.meta.records, db.meta.records);
        assert_eq!(back.memory_bytes(), 3 * 2 * 4);
        let hits = back.search(&[0.0, 1.0], 2).unwrap();
        assert_eq!(
            hits[0].iter().map(|h| h.index).collect::<Vec<_>>(),
            vec![1, 2]
        );
        assert!(back.search(&[0.0, 1.0, 2.0], 1).is_err());
        std::fs::remove_file(&path).unwrap();
    }

    #[test]
    fn refuses_corrupt_truncated_and_foreign_files() {
        let mut bytes = Vec::new();
        let path = std::env::temp_dir().join(format!("vgloc-store-c-{}.vgdb", std::process::id()));
        sample_db().save(&path).unwrap();
        bytes.extend(std::fs::read(&path).unwrap());
        std::fs::remove_file(&path).unwrap();
        let err = |b: &[u8]| Database::from_bytes(b).unwrap_err().to_string();
        let mut flipped = bytes.clone();
        let mid = flipped.len() / 2;
        flipped[mid] ^= 1;
        assert!(err(&flipped).contains("checksum"));
        assert!(err(&bytes[..bytes.len() - 5]).contains("checksum"));
        assert!(err(&bytes[..10]).contains("truncated"));
        assert!(err(b"PK\x03\x04 something else").contains("bad magic"));
        let mut future = bytes.clone();
        future[8] = 9;
        assert!(err(&future).contains("version 9"));
        // Mismatched sizes are refused at construction.
        let mut meta = sample_db().meta;
        meta.dim = 4;
        assert!(Database::new(meta, vec![0.0; 6]).is_err());
    }

    #[test]
    fn an_hnsw_link_to_a_node_below_its_level_is_refused_at_load() {
        // Node 0 (level 1) links on level 1 to node 1, which has level 0 only: the loader
        // accepted it and every search panicked slicing the upper links (found by the
        // `vgdb` fuzz target; fuzz/regressions/vgdb/).
        use crate::index::hnsw::Hnsw;
        let none = u32::MAX;
        let l0 = vec![1, none, none, none, 0, none, none, none];
        let bad = Hnsw::from_parts(2, 8, vec![1, 0], l0.clone(), vec![1, none], 0);
        let Err(e) = bad else {
            panic!("a link below its level was accepted")
        };
        let e = e.to_string();
        assert!(e.contains("below level 1"), "{e}");
        assert!(Hnsw::from_parts(2, 8, vec![1, 1], l0, vec![1, none, 0, none], 0).is_ok());
    }
}
