//! `POST /localize-seq`: an ordered sequence of frames in, ranked database sequences out,
//! built from the same steps as `POST /localize` (parameters, limits, backpressure).

use super::localize::{Estimate, Timings};
use super::params::{parse_localize, shown, Route};
use super::request_body::{bad_multipart, body_kind, multipart_of, BodyKind};
use crate::query::test_time::TestMethod;
use crate::server::http::errors::ApiError;
use crate::server::state::seq::SeqCandidate;
use crate::server::state::AppState;
use axum::body::Bytes;
use axum::extract::{Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use std::time::Instant;

/// Body of a successful `POST /localize-seq`.
#[derive(Debug, Serialize)]
pub struct LocalizeSeqResponse {
    /// Database sequences, best first.
    pub candidates: Vec<SeqCandidate>,
    /// Position of the centre frame of the best sequence (`null` for an empty database).
    pub estimate: Option<Estimate>,
    /// Where the time went (decode: all frames; extract: the sequence descriptor).
    pub timings_ms: Timings,
}

/// The `frame` parts of a `multipart/form-data` request, in order (another part is 400
/// `invalid_field`, as for `POST /localize`). The body is read up to `max_body` (413 past it); no frame is 400
/// `missing_frames`, more than `max_frames` 400 `too_many_frames` (giving the count).
pub async fn read_frames(
    req: Request,
    max_body: usize,
    max_frames: usize,
) -> Result<Vec<Bytes>, ApiError> {
    let (parts, body) = req.into_parts();
    let bytes = super::limits::read_limited(body, max_body).await?;
    let bad = bad_multipart;
    let mut form = multipart_of(parts, bytes).await?;
    let mut frames = Vec::new();
    let mut count = 0usize;
    let mut other = None;
    while let Some(field) = form
        .next_field()
        .await
        .map_err(|e| bad(format!("malformed multipart body: {}", e.body_text())))?
    {
        if field.name() != Some("frame") {
            other = other.or_else(|| Some(shown(field.name().unwrap_or(""))));
            continue;
        }
        count += 1;
        let data = field.bytes().await.map_err(|e| {
            bad(format!(
                "reading frame {count} (part \"frame\"): {}",
                e.body_text()
            ))
        })?;
        // Past the limit, keep counting (the body is already in memory) to report it.
        if count <= max_frames {
            frames.push(data);
        }
    }
    if count == 0 {
        let has = other.map_or(String::new(), |name| format!(" (it has {name:?})"));
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "missing_frames",
            format!(
                "the multipart form has no part named \"frame\"{has}; send 1 to {max_frames} frames in order"
            ),
        ));
    }
    if let Some(name) = other {
        return Err(super::request_body::unknown_part(&name, "frame"));
    }
    if count > max_frames {
        return Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "too_many_frames",
            format!("expected at most {max_frames} frames (limits.max_seq_frames), got {count}"),
        ));
    }
    Ok(frames)
}

/// `POST /localize-seq`: an ordered sequence of frames in, ranked database sequences out.
/// Needs a sequence database (409 `not_a_sequence_database` otherwise).
pub async fn localize_seq(State(st): State<AppState>, req: Request) -> Result<Response, ApiError> {
    let started = Instant::now();
    let svc = st.service()?;
    let limits = &st.config.limits;
    // Cheap checks first, so that a bad request gets its 4xx even under overload.
    let params = parse_localize(
        req.uri().query(),
        limits,
        &st.config.search,
        Route::Sequence,
    )?;
    let (k, search, near) = (params.k, params.search, params.near);
    svc.seq_meta()?;
    if body_kind(req.headers()).ok() != Some(BodyKind::Multipart) {
        let got: String = req
            .headers()
            .get(header::CONTENT_TYPE)
            .and_then(|v| v.to_str().ok())
            .map_or_else(
                || "no Content-Type".into(),
                |v| format!("Content-Type {:?}", v.chars().take(80).collect::<String>()),
            );
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!("{got}: send the frames as multipart/form-data, one part named \"frame\" per frame, in order"),
        ));
    }
    super::limits::check_declared_length(req.headers(), limits.max_body_bytes)?;
    let prior = svc.prior(near.as_ref())?;
    let admitted = st.backpressure.admit(&st.metrics)?;
    let work = async {
        let frames = read_frames(req, limits.max_body_bytes, limits.max_seq_frames).await?;
        svc.check_frame_count(frames.len())?;
        let target = Some(svc.decode_target(TestMethod::HardResize));
        let px = super::budget::charge(&frames, limits, target)?;
        let slot = st
            .backpressure
            .extraction_slot(&st.metrics, px.heavy)
            .await?;
        // One frame is decoded at a time: the largest one is what is held.
        let held = st.pixels.hold(px.largest, &st.metrics).await?;
        let decode_limits = limits.decode();
        let svc2 = svc.clone();
        st.run_blocking((admitted, slot, held), move || {
            let (d, times) = svc2.describe_frames(&frames, decode_limits)?;
            let (candidates, match_ms) = svc2.seq_candidates(&d, k, &search, prior.as_ref())?;
            Ok((candidates, times, match_ms))
        })
        .await
    };
    let (candidates, times, match_ms) = tokio::time::timeout(limits.timeout(), work)
        .await
        .map_err(|_| ApiError::timeout(limits.request_timeout_ms))??;
    let timings = Timings::new(&times, match_ms, started.elapsed().as_secs_f64() * 1e3);
    for (stage, ms) in timings.by_stage() {
        st.metrics.observe_seq_ms(stage, ms);
    }
    let estimate = candidates.first().map(|c| Estimate {
        utm_east: c.utm_east,
        utm_north: c.utm_north,
    });
    Ok(Json(LocalizeSeqResponse {
        candidates,
        estimate,
        timings_ms: timings,
    })
    .into_response())
}
