//! What the service holds once started: the database and the extraction pipeline, loaded
//! once, and the synchronous steps of a localization (run on blocking threads by the
//! handlers, never on the async runtime).

use super::errors::ApiError;
use crate::index::{Database, Metric};
use crate::query::{decode_image, Pipeline};
use anyhow::{ensure, Context, Result};
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

/// The loaded model and database.
pub struct Service {
    /// Descriptors and image metadata.
    pub db: Database,
    /// The pipeline the database was built with.
    pub pipeline: Pipeline,
    /// What `GET /v1/info` reports.
    pub info: Info,
}

/// Static facts about the loaded model and database.
#[derive(Debug, Clone, Serialize)]
pub struct Info {
    /// vgloc version of the server.
    pub version: String,
    /// Backbone name.
    pub model: String,
    /// SHA-256 of the ONNX file.
    pub model_sha256: String,
    /// Network input height in pixels (images are resized to it).
    pub input_height: usize,
    /// Network input width in pixels.
    pub input_width: usize,
    /// Aggregation of the feature map (`none` when the model outputs descriptors).
    pub aggregator: String,
    /// PCA output dimension, when the database uses PCA.
    pub pca_dim: Option<usize>,
    /// Descriptor dimension.
    pub descriptor_dim: usize,
    /// `inner_product` (higher score is closer) or `l2` (lower is closer).
    pub metric: String,
    /// Index type of the database, e.g. `Flat` (exact search) or `IVF1024,PQ32`.
    pub index_type: String,
    /// Images in the database.
    pub database_images: usize,
    /// Descriptor bytes held in RAM.
    pub database_memory_bytes: usize,
}

/// One ranked database image.
#[derive(Debug, Clone, Serialize)]
pub struct Candidate {
    /// 1 for the best match.
    pub rank: usize,
    /// Row of the image in the database (stable for a given database file).
    pub id: usize,
    /// Image path as recorded when the database was built.
    pub path: String,
    /// UTM easting in metres.
    pub utm_east: f64,
    /// UTM northing in metres.
    pub utm_north: f64,
    /// UTM zone such as `33T`, `null` when the file name had none.
    pub utm_zone: Option<String>,
    /// WGS84 latitude, when the file name has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lat: Option<f64>,
    /// WGS84 longitude, when the file name has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lon: Option<f64>,
    /// Similarity (inner product: higher is closer; l2: squared distance, lower is closer).
    pub score: f32,
}

/// Time of the synchronous stages of one image, in milliseconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct StageTimes {
    /// Decoding the image bytes.
    pub decode: f64,
    /// Preprocessing, backbone, aggregation, PCA.
    pub extract: f64,
}

fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

impl Service {
    /// Loads the database and the model it was built with (`model` overrides the recorded
    /// path; the SHA-256 must match), then describes one blank image to compile the model
    /// and check that its descriptors fit the database.
    pub fn load(db_path: &Path, model: Option<&Path>) -> Result<Service> {
        let db = Database::load(db_path)?;
        let pipeline = Pipeline::open(db.meta.pipeline.clone(), model)?;
        let p = pipeline.backbone().preprocess().clone();
        let blank = image::RgbImage::new(p.width as u32, p.height as u32);
        let d = pipeline
            .describe_image(&blank)
            .context("describing a warm-up image")?;
        ensure!(
            d.len() == db.meta.dim,
            "the model gives descriptors of dimension {} but the database holds dimension {}",
            d.len(),
            db.meta.dim
        );
        let info = Info {
            version: env!("CARGO_PKG_VERSION").to_string(),
            model: pipeline.backbone().name().to_string(),
            model_sha256: pipeline.config.model.sha256.clone(),
            input_height: p.height,
            input_width: p.width,
            aggregator: pipeline
                .config
                .aggregator
                .as_ref()
                .map_or_else(|| "none".to_string(), |a| a.name()),
            pca_dim: pipeline.config.pca.as_ref().map(|p| p.out_dim),
            descriptor_dim: db.meta.dim,
            metric: match db.meta.metric {
                Metric::InnerProduct => "inner_product",
                Metric::L2 => "l2",
            }
            .to_string(),
            index_type: db.index_type(),
            database_images: db.len(),
            database_memory_bytes: db.memory_bytes(),
        };
        Ok(Service { db, pipeline, info })
    }

    /// Decodes `bytes` (at most `max_pixels`) and describes the image. CPU-heavy.
    pub fn describe(
        &self,
        bytes: &[u8],
        max_pixels: u64,
    ) -> Result<(Vec<f32>, StageTimes), ApiError> {
        let t = Instant::now();
        let img = decode_image(bytes, max_pixels)?;
        let decode = ms(t);
        let t = Instant::now();
        let d = self
            .pipeline
            .describe_image(&img)
            .map_err(|e| ApiError::internal(format!("describing the image: {e:#}")))?;
        Ok((
            d,
            StageTimes {
                decode,
                extract: ms(t),
            },
        ))
    }

    /// The `k` best database images for one descriptor, best first, with the time taken.
    pub fn candidates(
        &self,
        descriptor: &[f32],
        k: usize,
    ) -> Result<(Vec<Candidate>, f64), ApiError> {
        let t = Instant::now();
        let hits = self
            .db
            .search(descriptor, k)
            .map_err(|e| ApiError::internal(format!("searching: {e:#}")))?;
        let out = hits
            .into_iter()
            .next()
            .unwrap_or_default()
            .into_iter()
            .enumerate()
            .filter_map(|(i, n)| {
                let r = self.db.meta.records.get(n.index)?;
                Some(Candidate {
                    rank: i + 1,
                    id: n.index,
                    path: r.path.display().to_string(),
                    utm_east: r.tag.east,
                    utm_north: r.tag.north,
                    utm_zone: r.tag.zone.map(|z| z.to_string()),
                    lat: r.tag.lat,
                    lon: r.tag.lon,
                    score: n.score,
                })
            })
            .collect();
        Ok((out, ms(t)))
    }
}
