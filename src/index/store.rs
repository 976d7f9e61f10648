//! The database file: everything needed to answer a query later — the pipeline that made
//! the descriptors (model hash, aggregator state, PCA), the image metadata and the
//! descriptors — versioned, checksummed and written atomically.
//!
//! Layout: `MAGIC` (8 bytes) · format version (u32 LE) · header length (u64 LE) ·
//! header JSON · descriptor count (u64 LE) · `n × dim` f32 LE · SHA-256 of all before.

use super::{Metric, Neighbor};
use crate::dataset::ImageRecord;
use crate::query::PipelineConfig;
use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::io::Write;
use std::path::Path;

const MAGIC: &[u8; 8] = b"VGLOCDB\n";
/// Format version written by this build; older or newer files are refused.
pub const FORMAT_VERSION: u32 = 1;

/// The JSON header of a database file.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DbMeta {
    /// vgloc version that wrote the file.
    pub vgloc_version: String,
    /// How descriptors were made; queries must be described the same way.
    pub pipeline: PipelineConfig,
    /// Similarity used for search.
    pub metric: Metric,
    /// Descriptor dimension.
    pub dim: usize,
    /// One record per descriptor row, in row order.
    pub records: Vec<ImageRecord>,
}

/// A descriptor database held in RAM.
#[derive(Debug, Clone)]
pub struct Database {
    /// Header: pipeline, metric, metadata.
    pub meta: DbMeta,
    /// `records.len() × dim` row-major descriptors.
    pub descriptors: Vec<f32>,
}

impl Database {
    /// Builds a database, checking that descriptors and records agree.
    pub fn new(meta: DbMeta, descriptors: Vec<f32>) -> Result<Self> {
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
        Ok(Database { meta, descriptors })
    }

    /// Number of database images.
    pub fn len(&self) -> usize {
        self.meta.records.len()
    }

    /// True when the database holds no image.
    pub fn is_empty(&self) -> bool {
        self.meta.records.is_empty()
    }

    /// Bytes held in RAM by descriptors (the part that grows with N × d).
    pub fn memory_bytes(&self) -> usize {
        self.descriptors.len() * std::mem::size_of::<f32>()
    }

    /// The `k` nearest images of each of the `queries` (`nq × dim`).
    pub fn search(&self, queries: &[f32], k: usize) -> Result<Vec<Vec<Neighbor>>> {
        ensure!(
            queries.len() % self.meta.dim == 0,
            "query descriptors of {} values do not fit dimension {}",
            queries.len(),
            self.meta.dim
        );
        super::search(
            &self.descriptors,
            self.meta.dim,
            queries,
            k,
            self.meta.metric,
        )
    }

    /// Writes the file atomically (temporary file in the same folder, then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let header = serde_json::to_vec(&self.meta)?;
        let mut buf = Vec::with_capacity(header.len() + self.descriptors.len() * 4 + 64);
        buf.extend_from_slice(MAGIC);
        buf.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        buf.extend_from_slice(&(header.len() as u64).to_le_bytes());
        buf.extend_from_slice(&header);
        buf.extend_from_slice(&(self.descriptors.len() as u64).to_le_bytes());
        for v in &self.descriptors {
            buf.extend_from_slice(&v.to_le_bytes());
        }
        let digest = Sha256::digest(&buf);
        buf.extend_from_slice(&digest);
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
        let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
        let write = || -> std::io::Result<()> {
            let mut f = std::fs::File::create(&tmp)?;
            f.write_all(&buf)?;
            f.sync_all()?;
            std::fs::rename(&tmp, path)
        };
        write().map_err(|e| {
            let _ = std::fs::remove_file(&tmp);
            anyhow::anyhow!("writing database {}: {e}", path.display())
        })
    }

    /// Reads and verifies a database file.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes =
            std::fs::read(path).with_context(|| format!("reading database {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("database {}", path.display()))
    }

    fn from_bytes(bytes: &[u8]) -> Result<Self> {
        if bytes.len() < 8 || &bytes[..8] != MAGIC {
            bail!("not a vgloc database (bad magic)");
        }
        ensure!(bytes.len() >= 8 + 4 + 8 + 8 + 32, "file is truncated");
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if version != FORMAT_VERSION {
            bail!("format version {version} is not supported by this build (expects {FORMAT_VERSION}); rebuild the database with `vgloc index`");
        }
        let (body, digest) = bytes.split_at(bytes.len() - 32);
        if Sha256::digest(body).as_slice() != digest {
            bail!("checksum mismatch: the file is corrupt or truncated");
        }
        let header_len = u64::from_le_bytes(body[12..20].try_into().expect("8 bytes")) as usize;
        let header_end = 20usize
            .checked_add(header_len)
            .filter(|&e| e + 8 <= body.len());
        let header_end = header_end.context("header length points past the end of the file")?;
        let meta: DbMeta =
            serde_json::from_slice(&body[20..header_end]).context("parsing the header")?;
        let count = u64::from_le_bytes(
            body[header_end..header_end + 8]
                .try_into()
                .expect("8 bytes"),
        ) as usize;
        let data = &body[header_end + 8..];
        ensure!(
            Some(data.len()) == count.checked_mul(4),
            "descriptor block has the wrong size"
        );
        let descriptors = data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect();
        Database::new(meta, descriptors)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::aggregate::Aggregator;
    use crate::aggregate::L2Mode;
    use crate::dataset::GeoTag;
    use crate::model::{ModelCard, OutputKind, Preprocess};
    use crate::query::ModelRef;

    fn sample_db() -> Database {
        let card = ModelCard {
            name: "m".into(),
            preprocess: Preprocess::default(),
            output: OutputKind::FeatureMap,
            channels: Some(2),
            stride: None,
            provenance: None,
            weights_sha256: None,
        };
        let pipeline = PipelineConfig {
            model: ModelRef {
                path: "m.onnx".into(),
                sha256: "ab".into(),
                card,
            },
            aggregator: Some(Aggregator::Gem {
                p: 3.0,
                l2: L2Mode::BeforePool,
            }),
            pca: None,
        };
        let records = ["@1@2@33@T@@@.jpg", "@3@4@33@T@@@.jpg", "@5@6@33@T@@@.jpg"]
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
        assert_eq!(back.descriptors, db.descriptors);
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
}
