//! What goes into the Milvus collections: the schemas, the columns of a batch of images,
//! the header row and the index each spec maps to.

use crate::dataset::{ImageRecord, UtmZone};
use crate::index::hnsw::EF_CONSTRUCTION;
use crate::index::{IndexSpec, Metric};
use anyhow::{bail, Result};
use milvus::data::FieldColumn;
use milvus::index::{IndexParams, IndexType, MetricType};
use milvus::schema::{CollectionSchema, CollectionSchemaBuilder, FieldSchema};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

/// Primary key field.
pub const ID: &str = "id";
/// Descriptor field.
pub const VECTOR: &str = "vector";
/// The full record as JSON.
pub const RECORD: &str = "record";
/// Longest record JSON / path stored (Milvus's VarChar limit is 65 535).
const MAX_TEXT: i32 = 8192;
/// Header / pipeline chunk field of the metadata collection.
pub const CHUNK: &str = "chunk";
/// Bytes of pipeline JSON per metadata row.
pub const CHUNK_BYTES: usize = 60_000;
/// Dimension of the metadata collection's placeholder vector (Milvus needs one).
pub const META_DIM: i64 = 2;
/// Format version of the header row.
pub const HEADER_VERSION: u32 = 1;

/// Row 0 of the metadata collection.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Header {
    /// Layout version ([`HEADER_VERSION`]).
    pub version: u32,
    /// vgloc version that created the collection.
    pub vgloc_version: String,
    /// Descriptor dimension.
    pub dim: usize,
    /// Similarity.
    pub metric: Metric,
    /// The index spec the collection was indexed with.
    pub index_spec: String,
    /// UTM zone of the images (`None`: zone-less geotags).
    pub zone: Option<UtmZone>,
    /// Rows of pipeline JSON after the header.
    pub pipeline_chunks: usize,
    /// SHA-256 of the pipeline JSON (checked when the chunks are joined again).
    pub pipeline_sha256: String,
}

/// The images collection.
pub fn image_schema(name: &str, dim: usize) -> Result<CollectionSchema> {
    Ok(
        CollectionSchemaBuilder::new(name, "vgloc descriptor database")
            .add_field(FieldSchema::new_primary_int64(ID, "image id", false))
            .add_field(FieldSchema::new_float_vector(
                VECTOR,
                "descriptor",
                dim as i64,
            ))
            .add_field(FieldSchema::new_double("east", "UTM easting, m"))
            .add_field(FieldSchema::new_double("north", "UTM northing, m"))
            .add_field(FieldSchema::new_varchar("zone", "UTM zone", 8))
            .add_field(FieldSchema::new_bool("has_lat_lon", "lat/lon known"))
            .add_field(FieldSchema::new_double("lat", "latitude, degrees"))
            .add_field(FieldSchema::new_double("lon", "longitude, degrees"))
            .add_field(FieldSchema::new_varchar(
                "path",
                "relative image path",
                MAX_TEXT,
            ))
            .add_field(FieldSchema::new_varchar(
                RECORD,
                "vgloc ImageRecord JSON",
                MAX_TEXT,
            ))
            .build()?,
    )
}

/// The header / pipeline collection.
pub fn meta_schema(name: &str) -> Result<CollectionSchema> {
    Ok(
        CollectionSchemaBuilder::new(name, "vgloc database header and pipeline")
            .add_field(FieldSchema::new_primary_int64(
                ID,
                "0: header, 1..: pipeline",
                false,
            ))
            .add_field(FieldSchema::new_varchar(CHUNK, "JSON", 65_535))
            .add_field(FieldSchema::new_float_vector(
                VECTOR,
                "placeholder",
                META_DIM,
            ))
            .build()?,
    )
}

/// The columns of `records` (ids `ids`, descriptors `n × dim`) in `schema`'s order.
pub fn image_columns(
    schema: &CollectionSchema,
    ids: &[i64],
    records: &[ImageRecord],
    descriptors: &[f32],
) -> Result<Vec<FieldColumn>> {
    let mut record_json = Vec::with_capacity(records.len());
    for r in records {
        let json = serde_json::to_string(r)?;
        if json.len() > MAX_TEXT as usize || r.path.to_string_lossy().len() > MAX_TEXT as usize {
            bail!(
                "the record of {} is longer than the {MAX_TEXT} bytes a Milvus row keeps",
                r.path.display()
            );
        }
        record_json.push(json);
    }
    let f = |name: &str| schema.get_field(name).expect("field of our schema");
    let doubles = |g: fn(&ImageRecord) -> f64| records.iter().map(g).collect::<Vec<f64>>();
    Ok(vec![
        FieldColumn::new(f(ID), ids.to_vec()),
        FieldColumn::new(f(VECTOR), descriptors.to_vec()),
        FieldColumn::new(f("east"), doubles(|r| r.tag.east)),
        FieldColumn::new(f("north"), doubles(|r| r.tag.north)),
        FieldColumn::new(
            f("zone"),
            records
                .iter()
                .map(|r| r.tag.zone.map_or(String::new(), |z| z.to_string()))
                .collect::<Vec<String>>(),
        ),
        FieldColumn::new(
            f("has_lat_lon"),
            records
                .iter()
                .map(|r| r.tag.lat.is_some() && r.tag.lon.is_some())
                .collect::<Vec<bool>>(),
        ),
        FieldColumn::new(f("lat"), doubles(|r| r.tag.lat.unwrap_or(0.0))),
        FieldColumn::new(f("lon"), doubles(|r| r.tag.lon.unwrap_or(0.0))),
        FieldColumn::new(
            f("path"),
            records
                .iter()
                .map(|r| r.path.to_string_lossy().into_owned())
                .collect::<Vec<String>>(),
        ),
        FieldColumn::new(f(RECORD), record_json),
    ])
}

/// The header and pipeline rows.
pub fn meta_columns(schema: &CollectionSchema, chunks: Vec<String>) -> Vec<FieldColumn> {
    let f = |name: &str| schema.get_field(name).expect("field of our schema");
    let n = chunks.len();
    vec![
        FieldColumn::new(f(ID), (0..n as i64).collect::<Vec<i64>>()),
        FieldColumn::new(f(CHUNK), chunks),
        FieldColumn::new(f(VECTOR), vec![0f32; n * META_DIM as usize]),
    ]
}

/// `json` cut into pieces of at most [`CHUNK_BYTES`] on character boundaries.
pub fn chunks(json: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = json;
    while !rest.is_empty() {
        let mut cut = rest.len().min(CHUNK_BYTES);
        while !rest.is_char_boundary(cut) {
            cut -= 1;
        }
        out.push(rest[..cut].to_string());
        rest = &rest[cut..];
    }
    out
}

/// Milvus's name of our metric (search parameter `metric_type`).
pub fn metric_name(m: Metric) -> &'static str {
    match m {
        Metric::InnerProduct => "IP",
        Metric::L2 => "L2",
    }
}

/// Milvus's metric for ours.
pub fn metric_type(m: Metric) -> MetricType {
    match m {
        Metric::InnerProduct => MetricType::IP,
        Metric::L2 => MetricType::L2,
    }
}

/// The Milvus index of `spec`, or why there is none.
pub fn index_params(spec: IndexSpec, metric: Metric) -> Result<IndexParams> {
    let p = |kv: &[(&str, usize)]| -> HashMap<String, String> {
        kv.iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect()
    };
    let (kind, params) = match spec {
        IndexSpec::Flat => (IndexType::Flat, p(&[])),
        IndexSpec::IvfFlat { nlist } => (IndexType::IvfFlat, p(&[("nlist", nlist)])),
        IndexSpec::IvfPq { nlist, m } => (
            IndexType::IvfPQ,
            p(&[("nlist", nlist), ("m", m), ("nbits", 8)]),
        ),
        IndexSpec::Hnsw { m } => (
            IndexType::HNSW,
            p(&[("M", m), ("efConstruction", EF_CONSTRUCTION)]),
        ),
        IndexSpec::Pq { .. } | IndexSpec::ImiPq { .. } => bail!(
            "index spec {spec} has no Milvus counterpart (Milvus has no PQ index without an \
             inverted file, and no inverted multi-index); use Flat, IVF{{n}},Flat, \
             IVF{{n}},PQ{{m}} or HNSW{{M}} (e.g. --index IVF1024,PQ{})",
            match spec {
                IndexSpec::Pq { m } | IndexSpec::ImiPq { m, .. } => m,
                _ => 16,
            }
        ),
    };
    Ok(IndexParams::new(
        format!("{VECTOR}_index"),
        kind,
        metric_type(metric),
        params,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunks_join_back_and_respect_characters() {
        let text = "é".repeat(CHUNK_BYTES) + "tail";
        let parts = chunks(&text);
        assert!(parts.iter().all(|p| p.len() <= CHUNK_BYTES));
        assert_eq!(parts.concat(), text);
        assert!(chunks("").is_empty());
    }

    #[test]
    fn specs_map_or_are_refused() {
        for s in ["Flat", "IVF64,Flat", "IVF64,PQ8", "HNSW16"] {
            assert!(
                index_params(s.parse().unwrap(), Metric::InnerProduct).is_ok(),
                "{s}"
            );
        }
        for s in ["PQ8", "IMI2x4,PQ8"] {
            let e = index_params(s.parse().unwrap(), Metric::L2).unwrap_err();
            assert!(e.to_string().contains("no Milvus counterpart"), "{e}");
        }
    }
}
