//! The Milvus backend: a database that lives in a Milvus collection
//! (`milvus://HOST:PORT/COLLECTION`), so that any number of stateless `vgloc serve`
//! replicas search and extend the same descriptors.
//!
//! Client: the official SDK (`milvus-sdk-rust` 3.0.3, its v1 API over gRPC), tested against
//! Milvus Standalone 2.3.5. Its async calls run on a small runtime of this store's own, so
//! that the [`DescriptorStore`] methods stay synchronous like the in-RAM ones.
//!
//! Layout: collection `COLLECTION` holds one row per image — `id` (Int64 primary key: the
//! row number for images copied by `vgloc push`), `vector` (FloatVector), and the geotag as
//! scalar fields `east`, `north` (Double, UTM metres), `zone` (VarChar), `lat`, `lon`
//! (Double, 0 when `has_lat_lon` is false), `path` (VarChar) and `record` (the full
//! [`ImageRecord`] as JSON, which is what answers are built from). Collection
//! `COLLECTION_vgloc` holds the database header (dimension, metric, index spec, zone) in row
//! 0 and the pipeline JSON (model SHA-256, aggregator weights, PCA) in rows 1.., 60 kB
//! each, so that a replica starts from the URL and the model file alone.
//!
//! Spec mapping (inner product or L2 as the database's metric): `Flat` → FLAT,
//! `IVF{n},Flat` → IVF_FLAT (nlist n), `IVF{n},PQ{m}` → IVF_PQ (nlist n, m, nbits 8),
//! `HNSW{M}` → HNSW (M, efConstruction 40 as ours). `PQ{m}` (PQ without an inverted file)
//! and `IMI2x{b},PQ{m}` have no Milvus counterpart and are refused.
//!
//! Consistency: reads (search, count, query) use Session consistency: the replica that added
//! an image finds it at once (the SDK carries its insert timestamp), the other replicas as
//! soon as Milvus has applied the insert (no wait for a timestamp; well under a second on
//! the Standalone of the tests, which print the delay they saw).

mod engine;
mod rows;

pub use engine::MilvusStore;

use anyhow::{bail, Context, Result};
use std::str::FromStr;

/// `HOST:PORT/COLLECTION` (what follows `milvus://`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MilvusUrl {
    /// `HOST:PORT`.
    pub address: String,
    /// Collection name.
    pub collection: String,
}

impl MilvusUrl {
    /// The gRPC endpoint the SDK connects to.
    pub fn endpoint(&self) -> String {
        format!("http://{}", self.address)
    }

    /// The collection holding header and pipeline.
    pub fn meta_collection(&self) -> String {
        format!("{}_vgloc", self.collection)
    }
}

impl std::fmt::Display for MilvusUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{}{}/{}",
            super::backend::MILVUS_SCHEME,
            self.address,
            self.collection
        )
    }
}

impl FromStr for MilvusUrl {
    type Err = anyhow::Error;

    /// Parses `HOST:PORT/COLLECTION`; the collection name follows Milvus's rule (a letter or
    /// `_`, then letters, digits and `_`, at most 255 characters).
    fn from_str(s: &str) -> Result<Self> {
        let shape = "expected milvus://HOST:PORT/COLLECTION, e.g. milvus://127.0.0.1:19530/city";
        let s = s.strip_prefix(super::backend::MILVUS_SCHEME).unwrap_or(s);
        let (address, collection) = s
            .split_once('/')
            .with_context(|| format!("{s:?} names no collection: {shape}"))?;
        let (host, port) = address
            .rsplit_once(':')
            .with_context(|| format!("{address:?} has no port: {shape}"))?;
        if host.is_empty() || port.parse::<u16>().is_err() {
            bail!("{address:?} is not HOST:PORT: {shape}");
        }
        let ok = collection.len() <= 200
            && collection
                .chars()
                .next()
                .is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
            && collection
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !ok {
            bail!(
                "{collection:?} is not a Milvus collection name (a letter or _, then letters, \
                 digits and _, at most 200 characters)"
            );
        }
        Ok(MilvusUrl {
            address: address.to_string(),
            collection: collection.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_are_parsed_and_bad_ones_refused() {
        let u: MilvusUrl = "milvus://127.0.0.1:19530/city_1".parse().unwrap();
        assert_eq!(u.address, "127.0.0.1:19530");
        assert_eq!(u.collection, "city_1");
        assert_eq!(u.endpoint(), "http://127.0.0.1:19530");
        assert_eq!(u.to_string(), "milvus://127.0.0.1:19530/city_1");
        for bad in [
            "milvus://host:19530",
            "milvus://host/city",
            "milvus://:19530/city",
            "milvus://host:99999/city",
            "milvus://host:19530/1city",
            "milvus://host:19530/ci-ty",
            "milvus://host:19530/",
        ] {
            assert!(bad.parse::<MilvusUrl>().is_err(), "{bad}");
        }
    }
}
