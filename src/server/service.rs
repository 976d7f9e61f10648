//! What the service holds once started: the database and the extraction pipeline, loaded
//! once, and the synchronous steps of a localization (run on blocking threads by the
//! handlers, never on the async runtime).

use super::errors::ApiError;
use crate::index::{Database, Metric};
use crate::query::{decode_image, Pipeline};
use crate::sequence::descriptors::check_pipeline;
use crate::sequence::{describe_sequence, load_sidecar, SeqAggregator, SeqMeta};
use anyhow::{ensure, Context, Result};
use axum::http::StatusCode;
use image::RgbImage;
use serde::Serialize;
use std::path::Path;
use std::time::Instant;

/// The loaded model and database.
pub struct Service {
    /// Descriptors and image metadata.
    pub db: Database,
    /// The pipeline the database was built with.
    pub pipeline: Pipeline,
    /// The frames of each row, when the database is a sequence database (`DB.seq.json`).
    pub seq: Option<SeqMeta>,
    /// What `GET /v1/info` reports.
    pub info: Info,
}

/// What `GET /v1/info` reports about a sequence database.
#[derive(Debug, Clone, Serialize)]
pub struct SeqInfo {
    /// `seqvlad`, `cat` or `mean`.
    pub aggregator: String,
    /// Frames per database sequence F.
    pub frames_per_sequence: usize,
    /// Frames a query sequence may have: exactly F for `cat`, otherwise 1 or more.
    pub query_frames: String,
    /// Database frames behind the sequences.
    pub database_frames: usize,
}

/// One ranked database sequence.
#[derive(Debug, Clone, Serialize)]
pub struct SeqCandidate {
    /// 1 for the best match.
    pub rank: usize,
    /// Row of the sequence in the database.
    pub id: usize,
    /// Similarity, as for single images.
    pub score: f32,
    /// UTM easting of the centre frame, in metres.
    pub utm_east: f64,
    /// UTM northing of the centre frame, in metres.
    pub utm_north: f64,
    /// UTM zone of the centre frame.
    pub utm_zone: Option<String>,
    /// WGS84 latitude of the centre frame, when its file name has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lat: Option<f64>,
    /// WGS84 longitude of the centre frame, when its file name has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lon: Option<f64>,
    /// Path of the centre frame.
    pub centre_path: String,
    /// Every frame of the sequence, in frame order.
    pub frames: Vec<SeqFrame>,
}

/// One frame of a database sequence.
#[derive(Debug, Clone, Serialize)]
pub struct SeqFrame {
    /// Index of the frame among the database frames (`DB.seq.json`).
    pub id: usize,
    /// Image path as recorded when the database was built.
    pub path: String,
    /// UTM easting in metres.
    pub utm_east: f64,
    /// UTM northing in metres.
    pub utm_north: f64,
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
    /// Present for a sequence database (rows are sequences of frames).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sequence: Option<SeqInfo>,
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
    /// and check that its descriptors fit the database. For a sequence database (one with
    /// a `DB.seq.json` sidecar) the warm-up is one sequence of F blank frames described as
    /// the database's sequences were (a `cat` descriptor has F times the per-image size).
    pub fn load(db_path: &Path, model: Option<&Path>) -> Result<Service> {
        let db = Database::load(db_path)?;
        let seq = load_sidecar(db_path, &db)?;
        let pipeline = Pipeline::open(db.meta.pipeline.clone(), model)?;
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
            db,
            pipeline,
            seq,
            info,
        })
    }

    /// The sidecar of a sequence database, or 409 `not_a_sequence_database`.
    pub fn seq_meta(&self) -> Result<&SeqMeta, ApiError> {
        self.seq.as_ref().ok_or_else(|| {
            ApiError::new(
                StatusCode::CONFLICT,
                "not_a_sequence_database",
                "the loaded database is a single-image database (it has no .seq.json sidecar): \
                 POST /localize-seq needs a server started on a database built with \
                 `vgloc index --seq-len F`; use POST /localize for single images",
            )
        })
    }

    /// Checks that `n` query frames can be matched against this sequence database:
    /// `seqvlad` and `mean` take any number, `cat` exactly the database's F (400
    /// `wrong_frame_count` otherwise).
    pub fn check_frame_count(&self, n: usize) -> Result<(), ApiError> {
        let s = self.seq_meta()?;
        if s.aggregator == SeqAggregator::Cat && n != s.window.len {
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "wrong_frame_count",
                format!(
                    "expected exactly {f} frames (a cat sequence database of {f}-frame sequences: \
                     its descriptors concatenate F frames), got {n}",
                    f = s.window.len
                ),
            ));
        }
        Ok(())
    }

    /// Decodes every frame (at most `max_pixels` each; an error names the 1-based frame)
    /// and describes them as one sequence. CPU-heavy.
    pub fn describe_frames(
        &self,
        frames: &[axum::body::Bytes],
        max_pixels: u64,
    ) -> Result<(Vec<f32>, StageTimes), ApiError> {
        let kind = self.seq_meta()?.aggregator;
        let t = Instant::now();
        let images = frames
            .iter()
            .enumerate()
            .map(|(i, b)| {
                decode_image(b, max_pixels).map_err(|e| {
                    let mut err = ApiError::from(e);
                    err.message = format!("frame {} of {}: {}", i + 1, frames.len(), err.message);
                    err
                })
            })
            .collect::<Result<Vec<RgbImage>, ApiError>>()?;
        let decode = ms(t);
        let t = Instant::now();
        let d = describe_sequence(&self.pipeline, kind, &images)
            .map_err(|e| ApiError::internal(format!("describing the sequence: {e:#}")))?;
        Ok((
            d,
            StageTimes {
                decode,
                extract: ms(t),
            },
        ))
    }

    /// The `k` best database sequences for one sequence descriptor, best first.
    pub fn seq_candidates(
        &self,
        descriptor: &[f32],
        k: usize,
    ) -> Result<(Vec<SeqCandidate>, f64), ApiError> {
        let s = self.seq_meta()?;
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
                let frames = s
                    .sequences
                    .get(n.index)?
                    .iter()
                    .filter_map(|&f| {
                        let fr = s.frames.get(f)?;
                        Some(SeqFrame {
                            id: f,
                            path: fr.path.display().to_string(),
                            utm_east: fr.tag.east,
                            utm_north: fr.tag.north,
                        })
                    })
                    .collect();
                Some(SeqCandidate {
                    rank: i + 1,
                    id: n.index,
                    score: n.score,
                    utm_east: r.tag.east,
                    utm_north: r.tag.north,
                    utm_zone: r.tag.zone.map(|z| z.to_string()),
                    lat: r.tag.lat,
                    lon: r.tag.lon,
                    centre_path: r.path.display().to_string(),
                    frames,
                })
            })
            .collect();
        Ok((out, ms(t)))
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
