//! Route handlers. `POST /localize` is built from reusable steps — [`parse_localize`],
//! [`read_image`], [`AppState::run_blocking`] — that a sequence endpoint or an add-images
//! endpoint can share.

use super::config::{Limits, Search};
use super::errors::ApiError;
use super::params::{parse_localize, shown, Route};
use super::service::{Candidate, Info, Service, StageTimes};
use super::AppState;
use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;
use std::sync::Arc;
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

/// How the image travels in the body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BodyKind {
    /// The body is the image.
    Raw,
    /// A `multipart/form-data` form with the image in field `image`.
    Multipart,
}

/// Media types accepted as a raw image body.
pub const IMAGE_TYPES: [&str; 3] = ["image/jpeg", "image/png", "image/webp"];

/// Which kind of body `headers` announce, or 415.
pub fn body_kind(headers: &HeaderMap) -> Result<BodyKind, ApiError> {
    let raw = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    let media = raw
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase();
    if IMAGE_TYPES.contains(&media.as_str()) {
        Ok(BodyKind::Raw)
    } else if media == "multipart/form-data" {
        Ok(BodyKind::Multipart)
    } else {
        let got = if media.is_empty() {
            "no Content-Type".to_string()
        } else {
            format!("Content-Type {media:?}")
        };
        Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            format!(
                "{got}: send the image as {} or as multipart/form-data with a field named \"image\"",
                IMAGE_TYPES.join(", ")
            ),
        ))
    }
}

/// A 400 `bad_multipart` with `message`.
pub fn bad_multipart(message: String) -> ApiError {
    ApiError::new(StatusCode::BAD_REQUEST, "bad_multipart", message)
}

/// The multipart form of `parts` over an already read `body`.
pub async fn multipart_of(
    parts: axum::http::request::Parts,
    body: Bytes,
) -> Result<Multipart, ApiError> {
    let req = Request::from_parts(parts, axum::body::Body::from(body));
    Multipart::from_request(req, &()).await.map_err(|e| {
        bad_multipart(format!(
            "not a valid multipart/form-data request: {}",
            e.body_text()
        ))
    })
}

/// The image bytes of a request whose body is `kind`: the body itself, or the part named
/// `image` of a multipart form, its only part (another part is 400 `invalid_field`, so that
/// a parameter sent as a form field, `-F k=3`, is not silently dropped). The body is read
/// up to `max_body_bytes` (413 past it).
pub async fn read_image(req: Request, kind: BodyKind, max_body: usize) -> Result<Bytes, ApiError> {
    let (parts, body) = req.into_parts();
    let bytes = super::limits::read_limited(body, max_body).await?;
    if kind == BodyKind::Raw {
        return Ok(bytes);
    }
    let bad = bad_multipart;
    let mut form = multipart_of(parts, bytes).await?;
    let (mut image, mut other) = (None, None);
    while let Some(field) = form
        .next_field()
        .await
        .map_err(|e| bad(format!("malformed multipart body: {}", e.body_text())))?
    {
        match field.name() {
            Some("image") if image.is_some() => {
                return Err(invalid_field(
                    "the form has more than one part named \"image\"; send one image",
                ))
            }
            Some("image") => {
                let data = field
                    .bytes()
                    .await
                    .map_err(|e| bad(format!("reading field \"image\": {}", e.body_text())))?;
                image = Some(data);
            }
            name => other = other.or_else(|| Some(shown(name.unwrap_or("")))),
        }
    }
    match (image, other) {
        (None, other) => Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "missing_image",
            match other {
                Some(name) => {
                    format!("the multipart form has no field named \"image\" (it has {name:?})")
                }
                None => "the multipart form has no field named \"image\"".to_string(),
            },
        )),
        (Some(_), Some(name)) => Err(unknown_part(&name, "image")),
        (Some(image), None) => Ok(image),
    }
}

/// A 400 `invalid_field`.
pub fn invalid_field(message: impl Into<String>) -> ApiError {
    ApiError::new(StatusCode::BAD_REQUEST, "invalid_field", message)
}

/// 400 `invalid_field` for a form part other than `expected`; query parameters such as `k`
/// belong in the query string.
pub fn unknown_part(name: &str, expected: &str) -> ApiError {
    invalid_field(format!(
        "unknown form part {name:?}: the form takes only parts named \"{expected}\" \
         (parameters such as k go in the query string)"
    ))
}

/// `POST /localize`: one image in, ranked geotagged candidates out. On a sequence database
/// the image is matched as a one-frame sequence (im2seq), which `seqvlad` and `mean`
/// databases allow and a `cat` database of F > 1 frames refuses (409 `needs_sequence`).
pub async fn localize(State(st): State<AppState>, req: Request) -> Result<Response, ApiError> {
    let started = Instant::now();
    let svc = st.service()?;
    if svc.seq.is_some() && svc.check_frame_count(1).is_err() {
        let f = svc.seq.as_ref().map_or(0, |s| s.window.len);
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "needs_sequence",
            format!(
                "the loaded database is a cat sequence database of {f}-frame sequences: a single \
                 image cannot be matched against it; POST {f} frames to /localize-seq"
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
        let px = super::budget::charge(&[&bytes], limits)?;
        let slot = st.backpressure.extraction_slot(&st.metrics).await?;
        let held = st.pixels.hold(px.largest, &st.metrics).await?;
        let max_pixels = limits.max_image_pixels;
        let svc2 = svc.clone();
        st.run_blocking((admitted, slot, held), move || {
            let (d, times) = svc2.describe_with(&bytes, max_pixels, tt.method)?;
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

#[derive(Serialize)]
struct Status {
    status: &'static str,
}

/// `GET /healthz`: the process answers.
pub async fn healthz() -> Json<impl Serialize> {
    Json(Status { status: "ok" })
}

/// `GET /readyz`: 200 once the model and database are loaded, 503 before, while draining
/// and while the database engine (Milvus) does not answer.
pub async fn readyz(State(st): State<AppState>) -> Result<Json<impl Serialize>, ApiError> {
    let svc = st.service()?;
    let ping = st.run_blocking((), move || {
        svc.db().check_ready().map_err(|e| {
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "database_unavailable",
                format!("{e:#}"),
            )
        })
    });
    ping.await?;
    Ok(Json(Status { status: "ready" }))
}

/// Body of `GET /v1/info`.
#[derive(Serialize)]
pub struct InfoResponse {
    /// Model and database facts.
    #[serde(flatten)]
    pub info: Info,
    /// The request limits in force.
    pub limits: Limits,
    /// Default and largest `nprobe` / `ef_search` of a request.
    pub search: Search,
}

/// `GET /v1/info`: model, aggregator, descriptor dimension, database size, index type.
pub async fn info(State(st): State<AppState>) -> Result<Json<InfoResponse>, ApiError> {
    let svc: Arc<Service> = st.service()?;
    let mut limits = st.config.limits.clone();
    limits.max_concurrent = limits.concurrency();
    Ok(Json(InfoResponse {
        info: svc.info_now(),
        limits,
        search: st.config.search.clone(),
    }))
}

/// `GET /metrics`: Prometheus text format.
pub async fn metrics(State(st): State<AppState>) -> impl IntoResponse {
    (
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        st.metrics.render(),
    )
}

/// Any path without a route: 404.
pub async fn not_found(req: Request) -> ApiError {
    let path: String = req.uri().path().chars().take(200).collect();
    ApiError::new(
        StatusCode::NOT_FOUND,
        "not_found",
        format!("no route for {path}; see openapi.yaml"),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn k_is_defaulted_capped_and_checked() {
        let l = Limits::default();
        let parse_k = |q: Option<&str>, l: &Limits| {
            parse_localize(q, l, &Search::default(), Route::Sequence).map(|p| p.k)
        };
        assert_eq!(parse_k(None, &l).unwrap(), l.default_k);
        assert_eq!(parse_k(Some("k=3"), &l).unwrap(), 3);
        assert_eq!(parse_k(Some("k=100"), &l).unwrap(), 100);
        for (q, code, needle) in [
            ("k=0", "invalid_parameter", "between 1 and 100"),
            ("k=101", "invalid_parameter", "maximum k of 100"),
            ("k=-1", "invalid_parameter", "between 1 and 100"),
            ("k=99999999999999999999999", "invalid_parameter", "between"),
            ("k=", "invalid_parameter", "between"),
            ("k=2&k=3", "invalid_parameter", "more than once"),
            ("K=3", "unknown_parameter", "\"K\""),
        ] {
            let e = parse_k(Some(q), &l).unwrap_err();
            assert_eq!((e.status, e.code), (StatusCode::BAD_REQUEST, code), "{q}");
            assert!(e.message.contains(needle), "{q}: {}", e.message);
        }
    }

    #[test]
    fn content_types() {
        let h = |v: &str| {
            let mut m = HeaderMap::new();
            m.insert(header::CONTENT_TYPE, v.parse().unwrap());
            m
        };
        assert_eq!(body_kind(&h("image/JPEG")).unwrap(), BodyKind::Raw);
        assert_eq!(
            body_kind(&h("multipart/form-data; boundary=x")).unwrap(),
            BodyKind::Multipart
        );
        let e = body_kind(&h("text/plain")).unwrap_err();
        assert_eq!(e.status, StatusCode::UNSUPPORTED_MEDIA_TYPE);
        assert!(body_kind(&HeaderMap::new()).is_err());
    }
}
