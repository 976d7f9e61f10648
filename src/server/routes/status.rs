//! What the service says about itself: `GET /healthz`, `GET /readyz`, `GET /v1/info`,
//! `GET /metrics`, and the 404 of a path without a route.

use crate::server::config::{Limits, Search};
use crate::server::http::errors::ApiError;
use crate::server::state::service::{Info, Service};
use crate::server::state::AppState;
use axum::extract::{Request, State};
use axum::http::{header, StatusCode};
use axum::response::IntoResponse;
use axum::Json;
use serde::Serialize;
use std::sync::Arc;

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
