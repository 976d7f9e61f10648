//! The sequence side of the service: what `/v1/info` says about a sequence database and
//! the synchronous steps of `POST /localize-seq` (checks, describing the frames, search).

use super::service::{ms, Service, StageTimes};
use crate::index::{GeoPrior, SearchParams};
use crate::query::test_time::TestMethod;
use crate::query::{decode_image_for, DecodeLimits};
use crate::sequence::{describe_sequence, SeqAggregator, SeqMeta};
use crate::server::http::errors::ApiError;
use axum::http::StatusCode;
use serde::Serialize;
use std::time::Instant;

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
    /// Image path as recorded when the database was built, made public
    /// ([`super::public_path::public_path`]: never an absolute server path).
    pub path: String,
    /// UTM easting in metres.
    pub utm_east: f64,
    /// UTM northing in metres.
    pub utm_north: f64,
}

impl Service {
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
    /// `seqvlad` and `mean` take any number; `cat`, `fc` and `transformer` exactly the
    /// database's F, `clip` exactly the F its whole-clip model takes (400 `wrong_frame_count`
    /// otherwise).
    pub fn check_frame_count(&self, n: usize) -> Result<(), ApiError> {
        let s = self.seq_meta()?;
        if s.aggregator.fixed_frames() && n != s.window.len {
            let why = match s.aggregator {
                SeqAggregator::Cat => "its descriptors concatenate F frames",
                SeqAggregator::Clip => "its clip model takes clips of exactly F frames",
                _ => "its trained layer takes F frames, one weight set per frame position",
            };
            return Err(ApiError::new(
                StatusCode::BAD_REQUEST,
                "wrong_frame_count",
                format!(
                    "expected exactly {f} frames (a {} sequence database of {f}-frame sequences: \
                     {why}), got {n}",
                    s.aggregator,
                    f = s.window.len
                ),
            ));
        }
        Ok(())
    }

    /// Decodes the frames one at a time (each within `limits`; an error names the
    /// 1-based frame), reducing each to the model's input size before the next is decoded
    /// (so a sequence never holds more than one full-size frame), and describes them as
    /// one sequence. CPU-heavy.
    pub fn describe_frames(
        &self,
        frames: &[axum::body::Bytes],
        limits: DecodeLimits,
    ) -> Result<(Vec<f32>, StageTimes), ApiError> {
        let meta = self.seq_meta()?;
        let (kind, layer) = (meta.aggregator, meta.layer.as_ref());
        let p = self.pipeline.backbone().preprocess();
        let t = Instant::now();
        let mut images = Vec::with_capacity(frames.len());
        for (i, b) in frames.iter().enumerate() {
            let target = Some(self.decode_target(TestMethod::HardResize));
            let full = decode_image_for(b, limits, target).map_err(|e| {
                let mut err = ApiError::from(e);
                err.message = format!("frame {} of {}: {}", i + 1, frames.len(), err.message);
                err
            })?;
            // The resize the backbone's preprocessing would do (same filter: same input).
            images.push(p.fit_image(&full).into_owned());
        }
        let decode = ms(t);
        // A request that timed out while decoding does not go on to extraction.
        crate::query::cancel::check()?;
        let t = Instant::now();
        let d = describe_sequence(&self.pipeline, kind, layer, &images)
            .map_err(|e| ApiError::internal(format!("describing the sequence: {e:#}")))?;
        Ok((
            d,
            StageTimes {
                decode,
                extract: ms(t),
            },
        ))
    }

    /// The `k` best database sequences for one sequence descriptor, best first (`params`:
    /// the knobs of approximate indexes).
    pub fn seq_candidates(
        &self,
        descriptor: &[f32],
        k: usize,
        params: &SearchParams,
        prior: Option<&GeoPrior>,
    ) -> Result<(Vec<SeqCandidate>, f64), ApiError> {
        let s = self.seq_meta()?;
        let t = Instant::now();
        let guard = self.db();
        // A sequence database is always a file loaded into RAM (Milvus holds single images).
        let db = guard
            .as_in_ram()
            .ok_or_else(|| ApiError::internal("a sequence database must be in RAM"))?;
        let hits = db
            .search_maybe_near(descriptor, k, params, prior)
            .map_err(|e| ApiError::internal(format!("searching: {e:#}")))?;
        let out = hits
            .into_iter()
            .next()
            .unwrap_or_default()
            .into_iter()
            .enumerate()
            .filter_map(|(i, n)| {
                let r = db.meta.records.get(n.index)?;
                let frames = s
                    .sequences
                    .get(n.index)?
                    .iter()
                    .filter_map(|&f| {
                        let fr = s.frames.get(f)?;
                        Some(SeqFrame {
                            id: f,
                            path: super::public_path::public_path(&fr.path),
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
                    centre_path: super::public_path::public_path(&r.path),
                    frames,
                })
            })
            .collect();
        Ok((out, ms(t)))
    }
}
