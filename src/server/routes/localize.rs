//! `POST /localize`, built from reusable steps — [`parse_localize`], [`read_image`],
//! [`AppState::run_blocking`] — that `POST /localize-seq` and `POST /v1/images` share.

use super::params::{parse_localize, Route};
use super::request_body::{body_kind, read_image};
use crate::server::http::errors::ApiError;
use crate::server::state::search::Candidate;
use crate::server::state::service::StageTimes;
use crate::server::state::AppState;
use axum::extract::{Request, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use std::time::Instant;

/// Body of a successful `POST /localize`.
#[derive(Debug, Serialize)]
pub struct LocalizeResponse {
    /// Database images, best first.
    pub candidates: Vec<Candidate>,
    /// The test-time method the query was described and matched with.
    pub test_method: &'static str,
    /// Position of the best candidate (`null` for an empty database).
    pub estimate: Option<Estimate>,
    /// Where the time went.
    pub timings_ms: Timings,
}

/// The estimated position: the top-1 candidate's.
#[derive(Debug, Serialize)]
pub struct Estimate {
    /// UTM easting in metres.
    pub utm_east: f64,
    /// UTM northing in metres.
    pub utm_north: f64,
}

/// Milliseconds per stage; `total` also covers the upload and any wait for a slot.
#[derive(Debug, Serialize)]
pub struct Timings {
    /// Decoding the image.
    pub decode: f64,
    /// Preprocessing, backbone, aggregation, PCA.
    pub extract: f64,
    /// Nearest-neighbour search.
    #[serde(rename = "match")]
    pub matching: f64,
    /// The whole request, as seen by the server.
    pub total: f64,
}

impl Timings {
    /// The stages measured on the blocking thread, the search, and the whole request.
    pub fn new(stages: &StageTimes, matching: f64, total: f64) -> Self {
        Timings {
            decode: stages.decode,
            extract: stages.extract,
            matching,
            total,
        }
    }

    /// `(stage label, ms)` as the `/metrics` histograms name them.
    pub fn by_stage(&self) -> [(&'static str, f64); 4] {
        [
            ("decode", self.decode),
            ("extract", self.extract),
            ("match", self.matching),
            ("total", self.total),
        ]
    }
}

/// `POST /localize`: one image in, ranked geotagged candidates out. On a sequence database
/// the image is matched as a one-frame sequence (im2seq), which `seqvlad` and `mean`
/// databases allow and a `cat`, `fc` or `transformer` database of F > 1 frames refuses
/// (409 `needs_sequence`).
pub async fn localize(State(st): State<AppState>, req: Request) -> Result<Response, ApiError> {
    let started = Instant::now();
    let svc = st.service()?;
    if svc.seq.is_some() && svc.check_frame_count(1).is_err() {
        let (f, kind) = svc.seq.as_ref().map_or((0, String::new()), |s| {
            (s.window.len, s.aggregator.to_string())
        });
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "needs_sequence",
            format!(
                "the loaded database is a {kind} sequence database of {f}-frame sequences: a \
                 single image cannot be matched against it; POST {f} frames to /localize-seq"
            ),
        ));
    }
    let limits = &st.config.limits;
    // Cheap checks first, so that a bad request gets its 4xx even under overload.
    let params = parse_localize(req.uri().query(), limits, &st.config.search, Route::Image)?;
    let (k, tt, search) = (params.k, params.test, params.search);
    svc.check_test_method(tt.method)?;
    let prior = svc.prior(params.near.as_ref())?;
    let kind = body_kind(req.headers())?;
    super::limits::check_declared_length(req.headers(), limits.max_body_bytes)?;
    let admitted = st.backpressure.admit(&st.metrics)?;
    let work = async {
        let bytes = read_image(req, kind, limits.max_body_bytes).await?;
        let target = Some(svc.decode_target(tt.method));
        let px = super::budget::charge(&[&bytes], limits, target)?;
        let slot = st
            .backpressure
            .extraction_slot(&st.metrics, px.heavy)
            .await?;
        let held = st.pixels.hold(px.largest, &st.metrics).await?;
        let decode_limits = limits.decode();
        let svc2 = svc.clone();
        st.run_blocking((admitted, slot, held), move || {
            let (d, times) = svc2.describe_with(&bytes, decode_limits, tt.method)?;
            let (candidates, match_ms) =
                svc2.candidates_with(&d, k, &tt, &search, prior.as_ref())?;
            Ok((candidates, times, match_ms))
        })
        .await
    };
    let (candidates, times, match_ms) = tokio::time::timeout(limits.timeout(), work)
        .await
        .map_err(|_| ApiError::timeout(limits.request_timeout_ms))??;
    let timings = Timings::new(&times, match_ms, started.elapsed().as_secs_f64() * 1e3);
    let m = &st.metrics;
    m.sized_pipelines.set(svc.sized.len() as i64);
    m.sized_compiled.set(svc.sized.compiled() as i64);
    for (stage, ms) in timings.by_stage() {
        m.observe_ms(stage, ms);
    }
    let estimate = candidates.first().map(|c| Estimate {
        utm_east: c.utm_east,
        utm_north: c.utm_north,
    });
    Ok(Json(LocalizeResponse {
        candidates,
        test_method: tt.method.name(),
        estimate,
        timings_ms: timings,
    })
    .into_response())
}
