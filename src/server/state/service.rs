//! What the service holds once started: the extraction pipeline and the database (its
//! handle: [`Database`]), loaded once, and the synchronous steps of describing a query (run
//! on blocking threads by the handlers, never on the async runtime). Searching is in
//! [`super::search`], sequences in [`super::seq`], adds and snapshots in [`super::updates`].

use super::versions::Database;
use crate::index::{open_store, Metric};
use crate::model::runtime::{RuntimeOptions, Threads};
use crate::query::crops::{decode_target, shorter_side_size};
use crate::query::describe::{PipelineCache, QueryDescriber};
use crate::query::test_time::TestMethod;
use crate::query::{decode_image_for, DecodeLimits, DecodeTarget, Pipeline};
use crate::sequence::descriptors::check_pipeline;
use crate::sequence::{describe_sequence, load_sidecar, SeqMeta};
use crate::server::http::errors::ApiError;
use crate::trainable::Layer;
use anyhow::{ensure, Context, Result};
use axum::http::StatusCode;
use image::RgbImage;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

/// Input sizes other than the database's kept compiled at once (test-time methods; a
/// `single_query` of every aspect ratio would otherwise compile without bound).
pub const SIZED_PIPELINES: usize = 8;

/// Largest backbone input of the test-time methods, in multiples of the database's input
/// pixels (an aspect ratio up to about 16 times the database's).
pub const MAX_RESIZED_FACTOR: usize = 16;

/// The loaded model and database.
pub struct Service {
    /// The database: its current version and what its updates share.
    pub database: Database,
    /// The pipeline the database was built with.
    pub pipeline: Pipeline,
    /// The backbone compiled for the other input sizes the test-time methods need.
    pub sized: PipelineCache,
    /// The frames of each row, when the database is a sequence database (`DB.seq.json`).
    pub seq: Option<SeqMeta>,
    /// What `GET /v1/info` reports, as loaded ([`Service::info_now`] has live counts).
    pub info: Info,
}

/// A service reads its database as its own: `svc.db()`, `svc.db_path` and the steps of
/// [`super::updates`] reach the [`Database`] through it.
impl std::ops::Deref for Service {
    type Target = Database;
    fn deref(&self) -> &Database {
        &self.database
    }
}

/// Static facts about the loaded model and database.
#[derive(Debug, Clone, Serialize)]
pub struct Info {
    /// vgloc version of the server.
    pub version: String,
    /// Backbone name.
    pub model: String,
    /// The runtime that runs it: `tract` or `onnxruntime`.
    pub runtime: String,
    /// Intra-op threads of one extraction while others run, and of a lone one.
    pub runtime_threads: Threads,
    /// SHA-256 of the ONNX file.
    pub model_sha256: String,
    /// Network input height in pixels (images are resized to it).
    pub input_height: usize,
    /// Network input width in pixels.
    pub input_width: usize,
    /// How an image reaches that size: `{"kind": "resize"}`, or MegaLoc's
    /// `{"kind": "round_to_multiple", "height", "width", "multiple"}` (a first resize, then
    /// each side to the nearest multiple).
    pub input_fit: crate::model::Fit,
    /// Aggregation of the feature map (`none` when the model outputs descriptors).
    pub aggregator: String,
    /// Parameters of the aggregation head.
    pub aggregator_params: usize,
    /// PCA output dimension, when the database uses PCA.
    pub pca_dim: Option<usize>,
    /// Descriptor dimension.
    pub descriptor_dim: usize,
    /// `inner_product` (higher score is closer) or `l2` (lower is closer).
    pub metric: String,
    /// Index type of the database, e.g. `Flat` (exact search) or `IVF1024,PQ32`.
    pub index_type: String,
    /// Present for a sequence database (rows are sequences of frames).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sequence: Option<SeqInfo>,
    /// Images in the database.
    pub database_images: usize,
    /// Descriptor bytes held in RAM.
    pub database_memory_bytes: usize,
    /// `ram` (a `.vgdb` file loaded into this process) or `milvus`.
    pub backend: &'static str,
}

/// What `GET /v1/info` reports about a sequence database.
#[derive(Debug, Clone, Serialize)]
pub struct SeqInfo {
    /// `seqvlad`, `cat`, `mean`, `fc` or `transformer`.
    pub aggregator: String,
    /// The trained layer of `fc` and `transformer` (`fc 336→112`, `transformer 6 blocks × 16
    /// heads, d 112, ff 448`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub layer: Option<String>,
    /// Frames per database sequence F.
    pub frames_per_sequence: usize,
    /// Frames a query sequence may have: exactly F for `cat`, `fc` and `transformer`,
    /// otherwise 1 or more.
    pub query_frames: String,
    /// Database frames behind the sequences.
    pub database_frames: usize,
}

/// Time of the synchronous stages of one image, in milliseconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct StageTimes {
    /// Decoding the image bytes.
    pub decode: f64,
    /// Preprocessing, backbone, aggregation, PCA.
    pub extract: f64,
}

/// Milliseconds since `since`.
pub(super) fn ms(since: Instant) -> f64 {
    since.elapsed().as_secs_f64() * 1e3
}

impl Service {
    /// Loads the database and the model it was built with (`model` overrides the recorded
    /// path; the SHA-256 must match), then describes one blank image to compile the model
    /// and check that its descriptors fit the database. For a sequence database (one with
    /// a `DB.seq.json` sidecar) the warm-up is one sequence of F blank frames described as
    /// the database's sequences were (a `cat` descriptor has F times the per-image size).
    pub fn load(db_path: &Path, model: Option<&Path>, runtime: &RuntimeOptions) -> Result<Service> {
        let db = open_store(db_path)?;
        let facts = db.facts();
        let seq = match db.as_in_ram() {
            Some(ram) => load_sidecar(db_path, ram)?,
            None => None,
        };
        let pipeline = Pipeline::open_with(facts.pipeline.clone(), model, runtime)?;
        let p = pipeline.backbone().preprocess().clone();
        let blank = image::RgbImage::new(p.width as u32, p.height as u32);
        let d = match &seq {
            None => pipeline
                .describe_image(&blank)
                .context("describing a warm-up image")?,
            Some(s) => {
                check_pipeline(&pipeline, s.aggregator)?;
                let frames = vec![blank; s.window.len.max(1)];
                describe_sequence(&pipeline, s.aggregator, s.layer.as_ref(), &frames)
                    .context("describing a warm-up sequence")?
            }
        };
        ensure!(
            d.len() == facts.dim,
            "the model gives descriptors of dimension {} but the database holds dimension {}",
            d.len(),
            facts.dim
        );
        let info = Info {
            version: env!("CARGO_PKG_VERSION").to_string(),
            model: pipeline.backbone().name().to_string(),
            runtime: pipeline.backbone().runtime().name().to_string(),
            runtime_threads: pipeline.backbone().threads(),
            model_sha256: pipeline.config.model.sha256.clone(),
            input_height: p.height,
            input_width: p.width,
            input_fit: p.fit,
            aggregator: pipeline
                .config
                .aggregator
                .as_ref()
                .map_or_else(|| "none".to_string(), |a| a.label()),
            aggregator_params: pipeline
                .config
                .aggregator
                .as_ref()
                .map_or(0, |a| a.cost(0, 0, 0).params),
            pca_dim: pipeline.config.pca.as_ref().map(|p| p.out_dim),
            descriptor_dim: facts.dim,
            metric: match facts.metric {
                Metric::InnerProduct => "inner_product",
                Metric::L2 => "l2",
            }
            .to_string(),
            index_type: facts.index_type,
            database_images: db.count()?,
            database_memory_bytes: db.memory_bytes(),
            backend: if db.as_in_ram().is_some() {
                "ram"
            } else {
                "milvus"
            },
            sequence: seq.as_ref().map(|s| SeqInfo {
                aggregator: s.aggregator.to_string(),
                layer: s.layer.as_ref().map(|l| l.label()),
                frames_per_sequence: s.window.len,
                query_frames: match s.aggregator.fixed_frames() {
                    true => format!("exactly {}", s.window.len),
                    false => "1 or more".into(),
                },
                database_frames: s.frames.len(),
            }),
        };
        Ok(Service {
            database: Database::new(db, db_path),
            pipeline,
            sized: PipelineCache::new(SIZED_PIPELINES),
            seq,
            info,
        })
    }

    /// [`Service::info`] with the current image count and memory (the count as loaded when
    /// the engine does not answer).
    pub fn info_now(&self) -> Info {
        let db = self.db();
        Info {
            database_images: db.count().unwrap_or(self.info.database_images),
            database_memory_bytes: db.memory_bytes(),
            ..self.info.clone()
        }
    }

    /// 409 `test_method_unsupported` for a method other than `hard_resize` on a sequence
    /// database (its descriptors are made from whole frames).
    pub fn check_test_method(&self, method: TestMethod) -> Result<(), ApiError> {
        if self.seq.is_some() && method != TestMethod::HardResize {
            return Err(ApiError::new(
                StatusCode::CONFLICT,
                "test_method_unsupported",
                format!(
                    "test_method={method} is not available on a sequence database (the loaded \
                     one matches images as one-frame sequences, described with hard_resize only); \
                     drop test_method or use a single-image database"
                ),
            ));
        }
        Ok(())
    }

    /// The smallest decoded size `method` needs on this database's input: a larger JPEG
    /// is decoded at reduced scale, and the pixel budgets are charged that size.
    pub fn decode_target(&self, method: TestMethod) -> DecodeTarget {
        let (h, w) = self.pipeline.backbone().preprocess().largest_size();
        decode_target(method, h, w)
    }

    /// Decodes `bytes` (within `limits`; a large JPEG at reduced scale) and describes
    /// the image. CPU-heavy.
    pub fn describe(
        &self,
        bytes: &[u8],
        limits: DecodeLimits,
    ) -> Result<(Vec<f32>, StageTimes), ApiError> {
        let t = Instant::now();
        let target = self.decode_target(TestMethod::HardResize);
        let img = decode_image_for(bytes, limits, Some(target))?;
        let decode = ms(t);
        // A request that timed out while decoding does not go on to extraction.
        crate::query::cancel::check()?;
        let t = Instant::now();
        let d = match &self.seq {
            None => self.pipeline.describe_image(&img),
            // A sequence database: the image is a one-frame sequence (im2seq).
            Some(s) => describe_sequence(
                &self.pipeline,
                s.aggregator,
                s.layer.as_ref(),
                std::slice::from_ref(&img),
            ),
        }
        .map_err(|e| ApiError::internal(format!("describing the image: {e:#}")))?;
        Ok((
            d,
            StageTimes {
                decode,
                extract: ms(t),
            },
        ))
    }

    /// Decodes `bytes` (within `limits`) and describes the image with test method
    /// `method`: one descriptor, or five for the per-crop methods (`nearest_crop`,
    /// `majority_voting`). The crops and sizes are those of `vgloc eval --test-method`.
    /// CPU-heavy.
    pub fn describe_with(
        &self,
        bytes: &[u8],
        limits: DecodeLimits,
        method: TestMethod,
    ) -> Result<(Vec<Vec<f32>>, StageTimes), ApiError> {
        if method == TestMethod::HardResize {
            let (d, times) = self.describe(bytes, limits)?;
            return Ok((vec![d], times));
        }
        self.check_test_method(method)?;
        let t = Instant::now();
        let img = decode_image_for(bytes, limits, Some(self.decode_target(method)))?;
        let decode = ms(t);
        // A request that timed out while decoding does not go on to extraction.
        crate::query::cancel::check()?;
        self.check_resized_size(&img, method)?;
        let t = Instant::now();
        let d = QueryDescriber::with_cache(&self.pipeline, method, &self.sized)
            .describe(&img)
            .map_err(|e| ApiError::internal(format!("describing the image ({method}): {e:#}")))?;
        Ok((
            d,
            StageTimes {
                decode,
                extract: ms(t),
            },
        ))
    }

    /// 400 `aspect_ratio_too_large` when the test-time methods would scale `img` (shorter
    /// side to the database's) to more than [`MAX_RESIZED_FACTOR`] times the database's
    /// input pixels: a very elongated image would otherwise make a huge backbone input.
    fn check_resized_size(&self, img: &RgbImage, method: TestMethod) -> Result<(), ApiError> {
        let p = self.pipeline.backbone().preprocess();
        let (h, w) = (img.height() as usize, img.width() as usize);
        let (rh, rw) = shorter_side_size(h, w, p.height.min(p.width));
        let max = MAX_RESIZED_FACTOR * p.height * p.width;
        if rh.saturating_mul(rw) > max {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "aspect_ratio_too_large",
                format!(
                    "test_method={method} would scale this {w} × {h} image to {rw} × {rh} pixels, \
                     over {MAX_RESIZED_FACTOR} × the database input of {} × {}; crop it to a \
                     less elongated shape or use test_method=hard_resize",
                    p.width, p.height
                ),
            ));
        }
        Ok(())
    }
}

/// A failed search: 503 `database_unavailable` when the engine does not answer (the
/// replica stays up and `/readyz` says so), 500 otherwise.
pub(crate) fn search_error(e: anyhow::Error) -> ApiError {
    let text = format!("{e:#}");
    if crate::index::backend::is_unavailable(&e) {
        ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            "database_unavailable",
            text,
        )
    } else {
        ApiError::internal(format!("searching: {text}"))
    }
}
