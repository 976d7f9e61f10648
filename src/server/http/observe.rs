//! The layer every request goes through, whatever its route: an id (its log span and the
//! `x-request-id` answer header), the request counters and in-flight gauge, the JSON error
//! envelope for any non-JSON error, and draining what the handler left of the body.

use super::errors;
use super::metrics::{GaugeGuard, Metrics};
use super::request;
use crate::server::config::Limits;
use axum::extract::{MatchedPath, Request};
use axum::middleware::Next;
use axum::response::Response;
use tracing::Instrument;

/// Gives each request an id (its log span and `x-request-id` answer header), counts
/// requests by route, method and status in `metrics`, tracks in-flight requests, turns any
/// non-JSON error into the error envelope and drains what the handler left of the body
/// (within `limits`).
pub async fn observe(metrics: &Metrics, limits: &Limits, req: Request, next: Next) -> Response {
    // The route template, not the raw path: unknown paths must not create new series.
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map_or_else(|| "unmatched".to_string(), |m| m.as_str().to_string());
    let method: &'static str = match req.method().as_str() {
        "GET" => "GET",
        "POST" => "POST",
        "PUT" => "PUT",
        "DELETE" => "DELETE",
        "HEAD" => "HEAD",
        "OPTIONS" => "OPTIONS",
        "PATCH" => "PATCH",
        _ => "other",
    };
    let id = request::request_id(req.headers());
    let span = tracing::info_span!(
        "request",
        id = id.to_str().unwrap_or_default(),
        method,
        route = %route
    );
    async move {
        let started = tokio::time::Instant::now();
        let _in_flight = GaugeGuard::new(&metrics.in_flight);
        let (req, body) = request::tap(req);
        let mut resp = errors::ensure_json(next.run(req).await).await;
        body.settle(&mut resp, limits.max_body_bytes, started + limits.timeout());
        let status = resp.status().as_u16();
        metrics.count(&route, method, status);
        tracing::info!(
            status,
            ms = started.elapsed().as_millis() as u64,
            "answered"
        );
        resp.headers_mut().insert(request::REQUEST_ID, id);
        resp
    }
    .instrument(span)
    .await
}
