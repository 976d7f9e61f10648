//! The retrieval service behind `vgloc serve`: axum on tokio, one model and one database
//! loaded at start-up, `POST /localize` answering ranked geotagged candidates.
//!
//! - [`config`]: TOML, `VGLOC_*` variables and flags.
//! - [`handlers`]: the routes; [`router`] lists them. A new endpoint (sequences, adding
//!   images behind authentication) is one more `.route(...)` in [`router`] (or a merged
//!   sub-router with its own auth layer) reusing [`handlers::read_image`],
//!   [`AppState::run_blocking`] and [`errors::ApiError`].
//! - [`limits`]: body limit, admission (429) and bounded concurrent extraction.
//! - [`metrics`]: Prometheus series. [`service`]: the loaded model and database.
//! - [`params`]: query strings (`k`, `test_method`, `majority_weight`).
//! - [`admin`]: `POST /v1/images` and `POST /v1/snapshot`, behind a bearer token;
//!   [`upload`] reads their form, [`updates`] changes and saves the database.
//! - [`ui`]: the web page (`GET /`), its map data and, behind `[ui] serve_images`, the
//!   database images (`GET /v1/images/{id}`).
//!
//! The listener is bound before the model and database load, so `/healthz` answers at once
//! and `/readyz` (and `/localize`) answer 503 until loading finishes.

pub mod admin;
pub mod budget;
pub mod config;
pub mod connections;
pub mod errors;
pub mod handlers;
pub mod lifecycle;
pub mod limits;
pub mod limits_config;
pub mod metrics;
pub mod near;
pub mod params;
pub mod public_path;
pub mod request;
pub mod seq;
pub mod seq_route;
pub mod serve;
pub mod service;
pub mod ui;
pub mod updates;
pub mod upload;
pub mod versions;

pub use config::ServerConfig;
pub use lifecycle::{run, shutdown_signal, Server};

use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::routing::{get, post};
use axum::Router;
use errors::ApiError;
use metrics::{GaugeGuard, Metrics};
use service::Service;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use tracing::Instrument;

/// Shared by every handler (cheap to clone).
#[derive(Clone)]
pub struct AppState(Arc<Shared>);

/// The fields behind [`AppState`].
pub struct Shared {
    /// The configuration in force.
    pub config: ServerConfig,
    /// Prometheus series.
    pub metrics: Metrics,
    /// Admission and extraction slots.
    pub backpressure: limits::Backpressure,
    /// Decoded pixels held by all requests at once.
    pub pixels: budget::PixelBudget,
    service: OnceLock<Arc<Service>>,
    draining: AtomicBool,
}

impl std::ops::Deref for AppState {
    type Target = Shared;
    fn deref(&self) -> &Shared {
        &self.0
    }
}

impl AppState {
    /// State for `config`, with nothing loaded yet.
    pub fn new(config: ServerConfig) -> Self {
        let backpressure =
            limits::Backpressure::new(config.limits.concurrency(), config.limits.queue);
        let pixels = budget::PixelBudget::new(config.limits.max_inflight_pixels);
        AppState(Arc::new(Shared {
            pixels,
            config,
            metrics: Metrics::new(),
            backpressure,
            service: OnceLock::new(),
            draining: AtomicBool::new(false),
        }))
    }

    /// The loaded service, or 503 while loading or draining.
    pub fn service(&self) -> Result<Arc<Service>, ApiError> {
        if self.draining.load(Ordering::Acquire) {
            return Err(ApiError::not_ready("the server is shutting down"));
        }
        self.0
            .service
            .get()
            .cloned()
            .ok_or_else(|| ApiError::not_ready("the model and database are still loading"))
    }

    /// Installs the loaded service and publishes its gauges.
    pub fn set_service(&self, svc: Service) {
        let i = &svc.info;
        let m = &self.metrics;
        m.db_images.set(i.database_images as i64);
        m.db_memory.set(i.database_memory_bytes as i64);
        m.dim.set(i.descriptor_dim as i64);
        m.info
            .with_label_values(&[
                &i.model,
                &i.aggregator,
                &i.index_type,
                &i.version,
                &i.runtime,
            ])
            .set(1);
        if self.0.service.set(Arc::new(svc)).is_ok() && !self.draining.load(Ordering::Acquire) {
            m.ready.set(1);
        }
    }

    /// Marks the server as draining: `/readyz` turns 503, in-flight requests go on.
    pub fn begin_drain(&self) {
        self.draining.store(true, Ordering::Release);
        self.metrics.ready.set(0);
    }

    /// Runs CPU-heavy `f` on tokio's blocking pool, holding `permits` until it returns
    /// (even if the request is cancelled or times out meanwhile, so the slot counts stay
    /// true). A panic in `f` becomes a 500.
    pub async fn run_blocking<T, P>(
        &self,
        permits: P,
        f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
    ) -> Result<T, ApiError>
    where
        T: Send + 'static,
        P: Send + 'static,
    {
        tokio::task::spawn_blocking(move || {
            let _held = permits;
            f()
        })
        .await
        .map_err(|e| ApiError::internal(format!("worker task failed: {e}")))?
    }
}

/// Every route of the service (documented in `openapi.yaml`).
pub const ROUTES: [(&str, &str); 13] = [
    ("post", "/localize"),
    ("post", "/localize-seq"),
    ("get", "/healthz"),
    ("get", "/readyz"),
    ("get", "/metrics"),
    ("get", "/v1/info"),
    ("post", "/v1/images"),
    ("post", "/v1/snapshot"),
    ("get", "/"),
    ("get", "/ui/{asset}"),
    ("get", "/v1/ui"),
    ("get", "/v1/positions"),
    ("get", "/v1/images/{id}"),
];

/// The router: routes, then the layers every route shares (metrics and JSON errors).
pub fn router(state: AppState) -> Router {
    let max_body = state.config.limits.max_body_bytes;
    Router::new()
        .route("/localize", post(handlers::localize))
        .route("/localize-seq", post(seq_route::localize_seq))
        .route("/healthz", get(handlers::healthz))
        .route("/readyz", get(handlers::readyz))
        .route("/metrics", get(handlers::metrics))
        .route("/v1/info", get(handlers::info))
        .route("/v1/images", post(admin::add_image))
        .route("/v1/snapshot", post(admin::snapshot))
        .route("/", get(ui::index))
        .route("/ui/{asset}", get(ui::asset))
        .route("/v1/ui", get(ui::ui_info))
        .route("/v1/positions", get(ui::positions))
        .route("/v1/images/{id}", get(ui::images::image))
        .fallback(handlers::not_found)
        // Extractors such as Multipart apply this limit; `read_image` enforces the same one.
        .layer(DefaultBodyLimit::max(max_body))
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .with_state(state)
}

/// Gives each request an id (its log span and `x-request-id` answer header), counts
/// requests by route, method and status, tracks in-flight requests, turns any non-JSON
/// error into the error envelope and drains what the handler left of the body.
async fn observe(State(st): State<AppState>, req: Request, next: Next) -> Response {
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
        let _in_flight = GaugeGuard::new(&st.metrics.in_flight);
        let (req, body) = request::tap(req);
        let mut resp = errors::ensure_json(next.run(req).await).await;
        let limits = &st.config.limits;
        body.settle(&mut resp, limits.max_body_bytes, started + limits.timeout());
        let status = resp.status().as_u16();
        st.metrics.count(&route, method, status);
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

#[cfg(test)]
mod tests {
    use super::*;

    fn call(agent: &ureq::Agent, method: &str, url: &str) -> (u16, serde_json::Value) {
        let r = match method {
            "GET" => agent.get(url).call(),
            _ => agent
                .post(url)
                .header("Content-Type", "image/jpeg")
                .send(&b"x"[..]),
        };
        let mut r = r.unwrap();
        let v = serde_json::from_slice(&r.body_mut().read_to_vec().unwrap()).unwrap();
        (r.status().as_u16(), v)
    }

    #[test]
    fn not_ready_while_loading_and_while_draining() {
        let cfg = ServerConfig {
            bind: "127.0.0.1:0".into(),
            db: Some("never-loaded.vgdb".into()),
            ..Default::default()
        };
        let state = AppState::new(cfg);
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap();
        let listener = rt
            .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
            .unwrap();
        let addr = listener.local_addr().unwrap();
        let app = router(state.clone());
        rt.spawn(async move { axum::serve(listener, app).await });
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .http_status_as_error(false)
            .proxy(None)
            .build()
            .into();
        let url = |p: &str| format!("http://{addr}{p}");
        assert_eq!(call(&agent, "GET", &url("/healthz")).0, 200);
        for (method, path) in [
            ("GET", "/readyz"),
            ("GET", "/v1/info"),
            ("POST", "/localize"),
            ("POST", "/localize-seq"),
        ] {
            let (status, v) = call(&agent, method, &url(path));
            assert_eq!(status, 503, "{path}");
            assert_eq!(v["error"]["code"], "not_ready");
            assert!(v["error"]["message"].as_str().unwrap().contains("loading"));
        }
        state.begin_drain();
        let (status, v) = call(&agent, "GET", &url("/readyz"));
        assert_eq!(status, 503);
        assert!(v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("shutting down"));
        assert_eq!(state.metrics.ready.get(), 0);
    }
}
