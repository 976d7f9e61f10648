//! The descriptor database and its search.
//!
//! - [`spec`]: FAISS-style factory strings (`Flat`, `IVF1024,Flat`, `PQ32`, `IVF1024,PQ32`,
//!   `IMI2x8,PQ16`, `HNSW32`) parsed into an [`IndexSpec`].
//! - [`ann`]: the [`Index`] those strings build — trained parts (coarse quantizer, PQ
//!   codebooks) shared by `S` shards that are searched in parallel and merged (the search
//!   itself is in `search.rs`, getting vectors back out in `reconstruct.rs`; the file
//!   sections in `codec.rs`).
//! - [`exact`] k-NN on a faer matrix product, [`pq`] product quantization with asymmetric
//!   distance tables, [`coarse`] IVF and inverted multi-index quantizers, [`hnsw`] the graph.
//! - [`store`]: the persistent database file (pipeline, metadata, index structures).
//! - [`backend`]: [`DescriptorStore`], the search interface of the in-RAM [`Database`]
//!   (`in_ram.rs`, with the geographic prior) and of the Milvus backend (`milvus`).
//! - [`npy`]: `.npy` reading and writing for export and benchmarks.

pub mod ann;
pub mod atomic;
pub mod backend;
pub mod coarse;
mod codec;
pub mod exact;
pub mod hnsw;
mod in_ram;
#[cfg(feature = "milvus")]
pub mod milvus;
pub mod npy;
pub mod pq;
mod reconstruct;
mod search;
pub(crate) mod simd;
pub mod spec;
pub mod store;
pub(crate) mod topk;

pub use ann::Index;
pub use backend::{is_milvus, open_store, push_to, DescriptorStore, GeoPrior, Hit, StoreFacts};
pub use exact::{search, Neighbor};
pub use spec::IndexSpec;
pub use store::{Database, DbMeta, PipelineBlob};

use serde::{Deserialize, Serialize};

/// Similarity used to rank database images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Metric {
    /// Inner product (cosine for unit descriptors); higher is closer.
    #[default]
    InnerProduct,
    /// Squared Euclidean distance; lower is closer.
    L2,
}

// The command line's names; serde keeps `inner_product`, and `FromStr` also takes it and
// `cosine`.
named_enum!(impl Metric {
    InnerProduct = "ip",
    L2 = "l2",
});

impl std::str::FromStr for Metric {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Self> {
        match s {
            "ip" | "inner_product" | "cosine" => Ok(Metric::InnerProduct),
            "l2" => Ok(Metric::L2),
            other => anyhow::bail!(
                "unknown metric {other:?}: expected {}",
                crate::names::or_list(Self::ALL, Self::as_str)
            ),
        }
    }
}

/// Search-time knobs of the approximate indexes (ignored by the others).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SearchParams {
    /// Inverted lists visited per query (IVF and IMI). FAISS's default is 1; ours is 16
    /// because a geo-localization user wants recall before speed.
    pub nprobe: usize,
    /// Candidate list size of the HNSW level-0 search (raised to `k` when smaller).
    /// FAISS's default is 16; ours is 64 for the same reason.
    pub ef_search: usize,
}

impl Default for SearchParams {
    fn default() -> Self {
        SearchParams {
            nprobe: 16,
            ef_search: 64,
        }
    }
}

/// How to build an index over a set of descriptors.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct IndexOptions {
    /// Which index.
    pub spec: IndexSpec,
    /// Number of shards (≥ 1): row `i` goes to shard `i % shards`.
    pub shards: usize,
    /// Seed of training-set sampling, k-means and HNSW levels.
    pub seed: u64,
}

impl Default for IndexOptions {
    fn default() -> Self {
        IndexOptions {
            spec: IndexSpec::Flat,
            shards: 1,
            seed: 0,
        }
    }
}

/// One shard, seed 0.
impl From<IndexSpec> for IndexOptions {
    fn from(spec: IndexSpec) -> Self {
        IndexOptions {
            spec,
            ..Default::default()
        }
    }
}
