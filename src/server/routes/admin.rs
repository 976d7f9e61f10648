//! The authenticated endpoints that change the loaded database: `POST /v1/images` adds one
//! geotagged image (no rebuild: the index's trained quantizers / graph take it as
//! [`crate::index::Database::add`] does), `POST /v1/snapshot` writes the database back to
//! disk. Both need `Authorization: Bearer TOKEN` ([`crate::server::config::Admin`]); without a
//! configured token they answer 403.

use super::position::geotag_and_name;
use super::request_body::{body_kind, BodyKind};
use super::upload::read_add_form;
use crate::query::test_time::TestMethod;
use crate::server::http::errors::ApiError;
use crate::server::state::AppState;
use axum::extract::{Request, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use sha2::{Digest, Sha256};

/// True when `a` and `b` are equal, in time independent of where they differ (and of
/// their lengths: the digests are compared).
fn same_token(a: &[u8], b: &[u8]) -> bool {
    let (da, db) = (Sha256::digest(a), Sha256::digest(b));
    let mut diff = 0u8;
    for (x, y) in da.iter().zip(db.iter()) {
        diff |= x ^ y;
    }
    // Keeps the optimizer from turning the fold into an early-exit comparison.
    std::hint::black_box(diff) == 0
}

/// Checks the bearer token: 403 `admin_disabled` when no token is configured, 401
/// `unauthorized` (with `WWW-Authenticate: Bearer`) when it is missing or wrong.
pub fn authorize(st: &AppState, headers: &HeaderMap) -> Result<(), ApiError> {
    let Some(token) = &st.config.admin.token else {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "admin_disabled",
            "adding images is disabled: configure an admin token (admin.token_file in the \
             configuration, or VGLOC_ADMIN_TOKEN) and restart the server",
        ));
    };
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| {
            let (scheme, rest) = v.trim().split_once(' ')?;
            scheme.eq_ignore_ascii_case("bearer").then(|| rest.trim())
        });
    match given {
        None => Err(ApiError::unauthorized(
            "this endpoint needs an admin token: send Authorization: Bearer TOKEN",
        )),
        Some(t) if !same_token(t.as_bytes(), token.expose()) => {
            tracing::warn!("admin request with a wrong token refused");
            Err(ApiError::unauthorized("the admin token is wrong"))
        }
        Some(_) => Ok(()),
    }
}

/// Refuses any query parameter (the admin endpoints take none).
fn no_params(query: Option<&str>) -> Result<(), ApiError> {
    match query.filter(|q| !q.is_empty()) {
        None => Ok(()),
        Some(q) => Err(ApiError::new(
            StatusCode::BAD_REQUEST,
            "unknown_parameter",
            format!(
                "this endpoint takes no query parameters; got {:?}",
                q.chars().take(40).collect::<String>()
            ),
        )),
    }
}

/// `POST /v1/images`: one geotagged image in, added to the loaded database (201).
pub async fn add_image(State(st): State<AppState>, req: Request) -> Result<Response, ApiError> {
    authorize(&st, req.headers())?;
    let svc = st.service()?;
    svc.check_addable()?;
    no_params(req.uri().query())?;
    if body_kind(req.headers()).ok() != Some(BodyKind::Multipart) {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "unsupported_media_type",
            "send multipart/form-data with a part \"image\" and the fields utm_east, utm_north \
             (optional utm_zone, lat, lon, name)",
        ));
    }
    let limits = &st.config.limits;
    super::limits::check_declared_length(req.headers(), limits.max_body_bytes)?;
    let admitted = st.backpressure.admit(&st.metrics)?;
    let work = async {
        let form = read_add_form(req, limits.max_body_bytes).await?;
        let (position, name) = geotag_and_name(&form)?;
        let image = form.image.ok_or_else(|| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "missing_image",
                "the multipart form has no part named \"image\"",
            )
        })?;
        let target = Some(svc.decode_target(TestMethod::HardResize));
        let px = super::budget::charge(&[&image], limits, target)?;
        let slot = st
            .backpressure
            .extraction_slot(&st.metrics, px.heavy)
            .await?;
        let held = st.pixels.hold(px.largest, &st.metrics).await?;
        let decode_limits = limits.decode();
        let svc2 = svc.clone();
        st.run_blocking((admitted, slot, held), move || {
            svc2.add_image(position, name, &image, decode_limits)
        })
        .await
    };
    let added = tokio::time::timeout(limits.timeout(), work)
        .await
        .map_err(|_| ApiError::timeout(limits.request_timeout_ms))??;
    let m = &st.metrics;
    m.db_images.set(added.database_images as i64);
    m.db_memory.set(added.database_memory_bytes as i64);
    m.db_added.inc();
    tracing::info!(id = added.id, path = %added.path, images = added.database_images, "image added");
    Ok((StatusCode::CREATED, Json(added)).into_response())
}

/// `POST /v1/snapshot`: writes the database (with every added image) atomically to
/// `admin.snapshot_path`, by default the file it was loaded from. No request timeout: the
/// write goes on to the end anyway.
pub async fn snapshot(State(st): State<AppState>, req: Request) -> Result<Response, ApiError> {
    authorize(&st, req.headers())?;
    let svc = st.service()?;
    no_params(req.uri().query())?;
    if svc.seq.is_some() {
        return Err(ApiError::new(
            StatusCode::CONFLICT,
            "sequence_database",
            "the loaded database is a sequence database, which cannot change: there is nothing \
             to snapshot",
        ));
    }
    let path = st
        .config
        .admin
        .snapshot_path
        .clone()
        .unwrap_or_else(|| svc.db_path.clone());
    let svc2 = svc.clone();
    let snap = st.run_blocking((), move || svc2.snapshot(&path)).await?;
    tracing::info!(path = %snap.path, images = snap.images, bytes = snap.bytes, "snapshot written");
    Ok(Json(snap).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_compare_by_value() {
        assert!(same_token(b"abc", b"abc"));
        assert!(!same_token(b"abc", b"abd"));
        assert!(!same_token(b"abc", b"abcd"));
        assert!(!same_token(b"", b"a"));
    }
}
