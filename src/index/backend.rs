//! The search interface every descriptor database offers, whether it lives in this process
//! ([`super::Database`], a `.vgdb` file) or in a vector database engine (`milvus://...`,
//! behind the `milvus` feature): k-NN search with an optional geographic prior, adding
//! images, and the facts `/v1/info` and `vgloc eval` report.

use super::{Metric, SearchParams};
use crate::dataset::{GeoTag, ImageRecord, UtmZone};
use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The error of an engine that does not answer (connection refused, timeout): the
/// server answers 503 and `/readyz` turns 503 until it answers again.
#[derive(Debug, thiserror::Error)]
#[error("the database engine at {address} does not answer: {reason}")]
pub struct EngineUnavailable {
    /// Where the engine was expected.
    pub address: String,
    /// What went wrong.
    pub reason: String,
}

/// True when `e` (or anything in its chain) is [`EngineUnavailable`].
pub fn is_unavailable(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.is::<EngineUnavailable>())
}

/// Opens the database at `location`: `milvus://HOST:PORT/COLLECTION` (an existing
/// collection written by `vgloc push` or `vgloc index --out milvus://...`) or a `.vgdb` file.
pub fn open_store(location: &Path) -> Result<Box<dyn DescriptorStore>> {
    match location
        .to_str()
        .and_then(|s| s.strip_prefix(MILVUS_SCHEME))
    {
        Some(rest) => open_milvus(rest),
        None => Ok(Box::new(super::Database::load(location)?)),
    }
}

/// Copies `db` into the Milvus collection `location` names (`milvus://HOST:PORT/COLLECTION`),
/// indexed as `spec` (default: `db`'s own); an existing collection is refused unless
/// `replace`. Image rows keep their row numbers as ids.
pub fn push_to(
    db: &super::Database,
    location: &Path,
    spec: Option<super::IndexSpec>,
    replace: bool,
) -> Result<Box<dyn DescriptorStore>> {
    let text = location.to_str().unwrap_or_default();
    anyhow::ensure!(
        is_milvus(location),
        "{text:?} is not a milvus://HOST:PORT/COLLECTION URL"
    );
    push_milvus(db, text, spec, replace)
}

#[cfg(feature = "milvus")]
fn push_milvus(
    db: &super::Database,
    url: &str,
    spec: Option<super::IndexSpec>,
    replace: bool,
) -> Result<Box<dyn DescriptorStore>> {
    let url: super::milvus::MilvusUrl = url.parse()?;
    Ok(Box::new(super::milvus::MilvusStore::push(
        db, &url, spec, replace,
    )?))
}

#[cfg(not(feature = "milvus"))]
fn push_milvus(
    _db: &super::Database,
    url: &str,
    _spec: Option<super::IndexSpec>,
    _replace: bool,
) -> Result<Box<dyn DescriptorStore>> {
    open_milvus(url.strip_prefix(MILVUS_SCHEME).unwrap_or(url))
}

/// The URL scheme of Milvus databases.
pub const MILVUS_SCHEME: &str = "milvus://";

/// True when `location` names a Milvus collection rather than a file.
pub fn is_milvus(location: &Path) -> bool {
    location
        .to_str()
        .is_some_and(|s| s.starts_with(MILVUS_SCHEME))
}

#[cfg(feature = "milvus")]
fn open_milvus(rest: &str) -> Result<Box<dyn DescriptorStore>> {
    Ok(Box::new(super::milvus::MilvusStore::open(&rest.parse()?)?))
}

#[cfg(not(feature = "milvus"))]
fn open_milvus(rest: &str) -> Result<Box<dyn DescriptorStore>> {
    anyhow::bail!(
        "{MILVUS_SCHEME}{rest}: this vgloc was built without the `milvus` feature; rebuild with \
         `cargo build --release --features milvus`"
    )
}

/// One database image a search returned.
#[derive(Debug, Clone, PartialEq)]
pub struct Hit {
    /// Its id: the row of a `.vgdb` file, the primary key in an engine (rows copied by
    /// `vgloc push` keep their row numbers).
    pub id: u64,
    /// Inner product (higher is closer) or squared L2 distance (lower is closer).
    pub score: f32,
    /// Its path and geotag.
    pub record: ImageRecord,
}

/// A geographic prior: only database images within `radius_m` of (`east`, `north`) are
/// ranked. Coordinates are UTM metres in the database's zone (the same plane as the
/// geotags, so that the distance is the one Recall@N is measured with).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GeoPrior {
    /// UTM easting of the centre, metres.
    pub east: f64,
    /// UTM northing of the centre, metres.
    pub north: f64,
    /// Radius, metres (> 0).
    pub radius_m: f64,
}

impl GeoPrior {
    /// True when `tag` lies within the radius (the circle's edge included).
    pub fn contains(&self, tag: &GeoTag) -> bool {
        (tag.east - self.east).hypot(tag.north - self.north) <= self.radius_m
    }
}

/// What a database is: dimension, metric and the pipeline its descriptors were made by.
#[derive(Debug, Clone)]
pub struct StoreFacts {
    /// Descriptor dimension.
    pub dim: usize,
    /// Similarity used for search.
    pub metric: Metric,
    /// The pipeline, opaque to this layer (see [`super::PipelineBlob`]).
    pub pipeline: super::PipelineBlob,
    /// Index type as a factory string (`Flat`, `HNSW32`, ...).
    pub index_type: String,
}

/// A descriptor database: in RAM ([`super::Database`]) or in an engine.
pub trait DescriptorStore: Send + Sync {
    /// Dimension, metric, pipeline and index type.
    fn facts(&self) -> StoreFacts;

    /// Number of database images (an engine is asked; it may lag a fresh insert).
    fn count(&self) -> Result<usize>;

    /// Bytes of search structures held in this process (0 for an engine, which holds
    /// them itself).
    fn memory_bytes(&self) -> usize;

    /// The `k` nearest images of each query (`nq × dim`), best first, optionally only
    /// among those inside `prior`.
    fn search(
        &self,
        queries: &[f32],
        k: usize,
        params: &SearchParams,
        prior: Option<&GeoPrior>,
    ) -> Result<Vec<Vec<Hit>>>;

    /// Adds images (`descriptors`: `records.len() × dim`, made by this database's
    /// pipeline) and returns their ids; nothing changes when an error is returned.
    fn add(&mut self, records: Vec<ImageRecord>, descriptors: &[f32]) -> Result<Vec<u64>>;

    /// Adds images through a shared reference, for a store whose data lives in an engine
    /// (no copy of the store is made and searches go on meanwhile); `None` for a store
    /// that changes only through [`DescriptorStore::add`] (in RAM: the server adds to a
    /// copy and swaps it in).
    fn add_shared(
        &self,
        _records: Vec<ImageRecord>,
        _descriptors: &[f32],
    ) -> Option<Result<Vec<u64>>> {
        None
    }

    /// The UTM zone of the database images (`None`: no zone recorded, or no image).
    fn zone(&self) -> Option<UtmZone>;

    /// Refuses `record` when its UTM zone differs from the database images' (or one of
    /// them has a zone and the other not).
    fn check_zone(&self, record: &ImageRecord) -> Result<()>;

    /// Every image with its id, in id order (for evaluation: positives need them all).
    fn all_records(&self) -> Result<Vec<(u64, ImageRecord)>>;

    /// Ok while the database answers (an engine is pinged; RAM always answers).
    fn check_ready(&self) -> Result<()> {
        Ok(())
    }

    /// The in-RAM database, when this is one (snapshots and sequence databases need it).
    fn as_in_ram(&self) -> Option<&super::Database> {
        None
    }
}
