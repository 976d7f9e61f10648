//! The web page of the service: `GET /` and its assets (embedded in the binary, Leaflet
//! vendored from its npm package under `vendor/leaflet/`, nothing fetched at run time),
//! `GET /v1/ui` (what the page may show), `GET /v1/positions` (every database position, for
//! the map) and, behind `[ui] serve_images`, `GET /v1/images/{id}` ([`images`]).

pub mod images;

use crate::query::test_time::TestMethod;
use crate::server::http::errors::ApiError;
use crate::server::state::service::search_error;
use crate::server::state::AppState;
use axum::extract::{Path, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde::Serialize;

/// One embedded file.
struct Asset {
    name: &'static str,
    content_type: &'static str,
    body: &'static str,
}

/// The page's files, served under `/ui/NAME` (the page itself is `/`).
const ASSETS: [Asset; 7] = [
    Asset {
        name: "app.js",
        content_type: "text/javascript; charset=utf-8",
        body: include_str!("app.js"),
    },
    Asset {
        name: "map.js",
        content_type: "text/javascript; charset=utf-8",
        body: include_str!("map.js"),
    },
    Asset {
        name: "geo.js",
        content_type: "text/javascript; charset=utf-8",
        body: include_str!("geo.js"),
    },
    Asset {
        name: "app.css",
        content_type: "text/css; charset=utf-8",
        body: include_str!("app.css"),
    },
    Asset {
        name: "leaflet.js",
        content_type: "text/javascript; charset=utf-8",
        body: include_str!("vendor/leaflet/leaflet.js"),
    },
    Asset {
        name: "leaflet.css",
        content_type: "text/css; charset=utf-8",
        body: include_str!("vendor/leaflet/leaflet.css"),
    },
    Asset {
        name: "LICENSE-leaflet.txt",
        content_type: "text/plain; charset=utf-8",
        body: include_str!("vendor/leaflet/LICENSE"),
    },
];

const INDEX_HTML: &str = include_str!("index.html");

/// Names of the assets under `/ui/` (for `openapi.yaml` and its test).
pub fn asset_names() -> Vec<&'static str> {
    ASSETS.iter().map(|a| a.name).collect()
}

fn text_response(content_type: &'static str, body: &'static str) -> Response {
    (
        [
            (header::CONTENT_TYPE, content_type),
            // Embedded files change only with the binary; revalidate rather than go stale.
            (header::CACHE_CONTROL, "no-cache"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        ],
        body,
    )
        .into_response()
}

/// `GET /`: the page. Its Content-Security-Policy allows only this server (and the tile
/// origin, when configured): the page works, and can only work, without the internet.
pub async fn index(State(st): State<AppState>) -> Response {
    let mut img = String::from("'self' blob: data:");
    if let Some(origin) = st.config.ui.tile_origin() {
        img.push(' ');
        img.push_str(origin);
    }
    let csp = format!(
        "default-src 'self'; img-src {img}; style-src 'self' 'unsafe-inline'; \
         script-src 'self'; connect-src 'self'; object-src 'none'; base-uri 'none'; \
         frame-ancestors 'none'"
    );
    let mut r = text_response("text/html; charset=utf-8", INDEX_HTML);
    if let Ok(v) = HeaderValue::from_str(&csp) {
        r.headers_mut().insert(header::CONTENT_SECURITY_POLICY, v);
    }
    r
}

/// `GET /ui/{asset}`: one of the page's files, or 404.
pub async fn asset(Path(name): Path<String>) -> Result<Response, ApiError> {
    ASSETS
        .iter()
        .find(|a| a.name == name)
        .map(|a| text_response(a.content_type, a.body))
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::NOT_FOUND,
                "not_found",
                format!(
                    "no asset {:?}; the assets are {}",
                    super::params::shown(&name),
                    asset_names().join(", ")
                ),
            )
        })
}

/// Body of `GET /v1/ui`.
#[derive(Serialize)]
pub struct UiInfo {
    /// Whether `GET /v1/images/{id}` answers (`[ui] serve_images`).
    pub serve_images: bool,
    /// Largest `max_side` of a thumbnail.
    pub max_thumbnail_side: u32,
    /// Map tile URL template, `null` for local metric coordinates.
    pub tile_url: Option<String>,
    /// Attribution of the tiles.
    pub tile_attribution: Option<String>,
    /// The `test_method` values of `POST /localize`.
    pub test_methods: Vec<&'static str>,
}

/// `GET /v1/ui`: the `[ui]` settings the page needs (no secret is among them).
pub async fn ui_info(State(st): State<AppState>) -> Json<UiInfo> {
    let ui = &st.config.ui;
    Json(UiInfo {
        serve_images: ui.serve_images,
        max_thumbnail_side: images::MAX_THUMBNAIL_SIDE,
        tile_url: ui.tile_url.clone(),
        tile_attribution: ui.tile_attribution.clone(),
        test_methods: TestMethod::ALL.map(TestMethod::name).to_vec(),
    })
}

/// Most positions `GET /v1/positions` returns; a larger database is subsampled evenly.
pub const MAX_POSITIONS: usize = 200_000;

/// Body of `GET /v1/positions`.
#[derive(Serialize)]
pub struct Positions {
    /// Rows in the database.
    pub total: usize,
    /// Every `stride`-th row is listed (1 unless `total` exceeds [`MAX_POSITIONS`]).
    pub stride: usize,
    /// The database's UTM zone such as `33T`, `null` when its file names have none.
    pub utm_zone: Option<String>,
    /// UTM eastings in metres, row `i × stride` at index `i`.
    pub east: Vec<f64>,
    /// UTM northings in metres, in the same order.
    pub north: Vec<f64>,
}

/// `GET /v1/positions`: the position of every database row (a sequence database: each
/// sequence's centre frame), for the page's map.
pub async fn positions(State(st): State<AppState>) -> Result<Json<Positions>, ApiError> {
    let svc = st.service()?;
    let all = svc.db().all_records().map_err(search_error)?;
    let records: Vec<_> = all.into_iter().map(|(_, r)| r).collect();
    let stride = records.len().div_ceil(MAX_POSITIONS).max(1);
    let listed = || records.iter().step_by(stride);
    Ok(Json(Positions {
        total: records.len(),
        stride,
        utm_zone: records
            .iter()
            .find_map(|r| r.tag.zone)
            .map(|z| z.to_string()),
        east: listed().map(|r| r.tag.east).collect(),
        north: listed().map(|r| r.tag.north).collect(),
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_asset_is_embedded_and_referenced_by_the_page() {
        for a in &ASSETS {
            assert!(!a.body.is_empty(), "{}", a.name);
            if a.name.ends_with(".js") || a.name.ends_with(".css") {
                assert!(
                    INDEX_HTML.contains(&format!("/ui/{}", a.name)),
                    "index.html does not load {}",
                    a.name
                );
            }
        }
        assert!(ASSETS[6].body.contains("BSD 2-Clause"));
    }
}
