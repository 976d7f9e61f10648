//! What the service holds once started: the database and the extraction pipeline, loaded
//! once, and the synchronous steps of a localization (run on blocking threads by the
//! handlers, never on the async runtime).

use super::errors::ApiError;
use super::near::{place, Near};
pub use super::seq::{SeqCandidate, SeqFrame, SeqInfo};
use crate::index::{open_store, DescriptorStore, GeoPrior, Hit, Metric, Neighbor, SearchParams};
use crate::model::runtime::{RuntimeOptions, Threads};
use crate::query::crops::shorter_side_size;
use crate::query::describe::{PipelineCache, QueryDescriber};
use crate::query::test_time::{merge_results, TestMethod, TestTimeOptions};
use crate::query::{decode_image, Pipeline};
use crate::sequence::descriptors::check_pipeline;
use crate::sequence::{describe_sequence, load_sidecar, SeqAggregator, SeqMeta};
use anyhow::{ensure, Context, Result};
use arc_swap::ArcSwap;
use axum::http::StatusCode;
use image::RgbImage;
use serde::Serialize;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// Input sizes other than the database's kept compiled at once (test-time methods; a
/// `single_query` of every aspect ratio would otherwise compile without bound).
pub const SIZED_PIPELINES: usize = 8;

/// Largest backbone input of the test-time methods, in multiples of the database's input
/// pixels (an aspect ratio up to about 16 times the database's).
pub const MAX_RESIZED_FACTOR: usize = 16;

/// The loaded model and database.
pub struct Service {
    /// Descriptors and image metadata, in RAM or in an engine, copy-on-write: searches
    /// and snapshots load the current version without any lock; `POST /v1/images` adds to
    /// a copy of an in-RAM database and swaps it in (an engine adds in place), so a reader
    /// never waits on a writer.
    pub db: ArcSwap<Box<dyn DescriptorStore>>,
    /// The copy adds write to, one at a time (in RAM; see `server/versions.rs`).
    pub(super) standby: Mutex<super::versions::Standby>,
    /// The file the database was loaded from (or its `milvus://` URL).
    pub db_path: PathBuf,
    /// The pipeline the database was built with.
    pub pipeline: Pipeline,
    /// The backbone compiled for the other input sizes the test-time methods need.
    pub sized: PipelineCache,
    /// The frames of each row, when the database is a sequence database (`DB.seq.json`).
    pub seq: Option<SeqMeta>,
    /// What `GET /v1/info` reports, as loaded ([`Service::info_now`] has live counts).
    pub info: Info,
    /// Taken by snapshots, one at a time (they share a temporary file name).
    pub(super) snapshot_lock: Mutex<()>,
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

/// One ranked database image.
#[derive(Debug, Clone, Serialize)]
pub struct Candidate {
    /// 1 for the best match.
    pub rank: usize,
    /// Row of the image in the database (stable for a given database file).
    pub id: usize,
    /// Image path as recorded when the database was built, made public
    /// ([`super::public_path::public_path`]: never an absolute server path).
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
                describe_sequence(&pipeline, s.aggregator, &frames)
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
            aggregator: pipeline
                .config
                .aggregator
                .as_ref()
                .map_or_else(|| "none".to_string(), |a| a.name()),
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
                frames_per_sequence: s.window.len,
                query_frames: match s.aggregator {
                    SeqAggregator::Cat => format!("exactly {}", s.window.len),
                    _ => "1 or more".into(),
                },
                database_frames: s.frames.len(),
            }),
        };
        Ok(Service {
            db: ArcSwap::from_pointee(db),
            standby: Mutex::default(),
            db_path: db_path.to_path_buf(),
            pipeline,
            sized: PipelineCache::new(SIZED_PIPELINES),
            seq,
            info,
            snapshot_lock: Mutex::new(()),
        })
    }

    /// The current version of the database (never waits: an add in progress works on
    /// its own copy, and a version stays valid for as long as a reader holds it).
    pub fn db(&self) -> Arc<Box<dyn DescriptorStore>> {
        self.db.load_full()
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
        let d = match &self.seq {
            None => self.pipeline.describe_image(&img),
            // A sequence database: the image is a one-frame sequence (im2seq).
            Some(s) => describe_sequence(&self.pipeline, s.aggregator, std::slice::from_ref(&img)),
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

    /// Decodes `bytes` (at most `max_pixels`) and describes the image with test method
    /// `method`: one descriptor, or five for the per-crop methods (`nearest_crop`,
    /// `majority_voting`). The crops and sizes are those of `vgloc eval --test-method`.
    /// CPU-heavy.
    pub fn describe_with(
        &self,
        bytes: &[u8],
        max_pixels: u64,
        method: TestMethod,
    ) -> Result<(Vec<Vec<f32>>, StageTimes), ApiError> {
        if method == TestMethod::HardResize {
            let (d, times) = self.describe(bytes, max_pixels)?;
            return Ok((vec![d], times));
        }
        self.check_test_method(method)?;
        let t = Instant::now();
        let img = decode_image(bytes, max_pixels)?;
        let decode = ms(t);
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

    /// The prior of `near` in this database's plane (400 when it cannot be placed).
    pub fn prior(&self, near: Option<&Near>) -> Result<Option<GeoPrior>, ApiError> {
        near.map(|n| place(n, &**self.db())).transpose()
    }

    /// The `k` best database images for the descriptors of one query (one per crop), merged
    /// as `vgloc eval` merges them for `tt`'s method, with the time taken; `params` are the
    /// knobs of approximate indexes, `prior` the geographic prior.
    pub fn candidates_with(
        &self,
        descriptors: &[Vec<f32>],
        k: usize,
        tt: &TestTimeOptions,
        params: &SearchParams,
        prior: Option<&GeoPrior>,
    ) -> Result<(Vec<Candidate>, f64), ApiError> {
        let t = Instant::now();
        let db = self.db();
        let flat: Vec<f32> = descriptors.iter().flatten().copied().collect();
        let hits = db
            .search(&flat, tt.method.search_depth(k), params, prior)
            .map_err(search_error)?;
        let metric = db.facts().metric;
        drop(db);
        let (lists, records) = by_id(hits);
        let merged: Vec<Neighbor> = merge_results(&lists, k, tt, metric);
        let out = merged
            .into_iter()
            .enumerate()
            .filter_map(|(i, n)| {
                let r = records.get(&(n.index as u64))?;
                Some(Candidate {
                    rank: i + 1,
                    id: n.index,
                    path: super::public_path::public_path(&r.path),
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

/// Neighbour lists keyed by image id (what the crop merging works on) and the records
/// behind them.
fn by_id(
    hits: Vec<Vec<Hit>>,
) -> (
    Vec<Vec<Neighbor>>,
    HashMap<u64, crate::dataset::ImageRecord>,
) {
    let mut records = HashMap::new();
    let lists = hits
        .into_iter()
        .map(|l| {
            l.into_iter()
                .map(|h| {
                    let n = Neighbor {
                        index: h.id as usize,
                        score: h.score,
                    };
                    records.insert(h.id, h.record);
                    n
                })
                .collect()
        })
        .collect();
    (lists, records)
}

/// A failed search: 503 `database_unavailable` when the engine does not answer (the
/// replica stays up and `/readyz` says so), 500 otherwise.
pub(super) fn search_error(e: anyhow::Error) -> ApiError {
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
