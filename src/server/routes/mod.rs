//! The routes: one file per family — [`localize`], [`localize_seq`], [`admin`] (with the
//! form of [`upload`] and its [`position`]), [`ui`] (the page, its assets and the database images) and
//! [`status`] (health, readiness, info, metrics) — each handler taking the state it needs
//! as an argument; what they share to read a request: [`params`] (query strings),
//! [`request_body`] (body kinds, images, multipart forms), [`limits`] (the body limit) and
//! [`budget`] (the pixels of one request). [`router`] lists them all and adds the layers
//! every route shares.

pub mod admin;
pub mod budget;
pub mod limits;
pub mod localize;
pub mod localize_seq;
pub mod params;
pub mod position;
pub mod request_body;
pub mod status;
pub mod ui;
pub mod upload;

use crate::server::http::observe;
use crate::server::state::AppState;
use axum::extract::{DefaultBodyLimit, Request, State};
use axum::middleware::{self, Next};
use axum::response::Response;
use axum::routing::{get, post};
use axum::Router;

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
        .route("/localize", post(localize::localize))
        .route("/localize-seq", post(localize_seq::localize_seq))
        .route("/healthz", get(status::healthz))
        .route("/readyz", get(status::readyz))
        .route("/metrics", get(status::metrics))
        .route("/v1/info", get(status::info))
        .route("/v1/images", post(admin::add_image))
        .route("/v1/snapshot", post(admin::snapshot))
        .route("/", get(ui::index))
        .route("/ui/{asset}", get(ui::asset))
        .route("/v1/ui", get(ui::ui_info))
        .route("/v1/positions", get(ui::positions))
        .route("/v1/images/{id}", get(ui::images::image))
        .fallback(status::not_found)
        // Extractors such as Multipart apply this limit; `read_image` enforces the same one.
        .layer(DefaultBodyLimit::max(max_body))
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .with_state(state)
}

/// [`observe::observe`] with the series and limits of `st`.
async fn observe(State(st): State<AppState>, req: Request, next: Next) -> Response {
    observe::observe(&st.metrics, &st.config.limits, req, next).await
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::config::ServerConfig;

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
