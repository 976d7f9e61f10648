//! `GET /v1/images/{id}`: the image of one database row (a sequence database: the row's
//! centre frame), or a JPEG thumbnail of it with `?max_side=N`. The file is the one the
//! database recorded for that row, never a path from the request: `id` must be a row
//! number, so `..`, absolute paths and anything else that is not one get 404.

use super::super::params::{once, pairs, shown, unknown};
use crate::query::{decode_image, DecodeLimits};
use crate::server::http::errors::ApiError;
use crate::server::state::service::search_error;
use crate::server::state::AppState;
use axum::extract::{Path, Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use image::codecs::jpeg::JpegEncoder;
use image::ImageFormat;
use std::path::PathBuf;

/// Largest `max_side` of a thumbnail, in pixels.
pub const MAX_THUMBNAIL_SIDE: u32 = 1024;

/// JPEG quality of thumbnails.
const THUMBNAIL_QUALITY: u8 = 85;

fn not_found(message: String) -> ApiError {
    ApiError::new(StatusCode::NOT_FOUND, "image_not_found", message)
}

/// The row number `id` names: only ASCII digits (no sign, no path), below `rows`.
fn row_of(id: &str, rows: usize) -> Result<usize, ApiError> {
    let range = || match rows {
        0 => "the database is empty".to_string(),
        n => format!("ids are database rows 0 to {}", n - 1),
    };
    if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
        return Err(not_found(format!(
            "{:?} is not a database row: {}",
            shown(id),
            range()
        )));
    }
    match id.parse::<usize>() {
        Ok(row) if row < rows => Ok(row),
        _ => Err(not_found(format!(
            "no database row {}: {}",
            shown(id),
            range()
        ))),
    }
}

/// `max_side` from the query string (`None`: the original file).
fn max_side(query: Option<&str>) -> Result<Option<u32>, ApiError> {
    let mut side = None;
    for (key, value) in pairs(query) {
        let (key, value) = (key.as_str(), value.as_str());
        if key != "max_side" {
            return Err(unknown(key, "the only parameter is max_side"));
        }
        once(&side, key)?;
        let v = value
            .parse::<u32>()
            .ok()
            .filter(|v| (1..=MAX_THUMBNAIL_SIDE).contains(v))
            .ok_or_else(|| {
                ApiError::bad_param(format!(
                    "max_side must be an integer between 1 and {MAX_THUMBNAIL_SIDE}; got {:?}",
                    shown(value)
                ))
            })?;
        side = Some(v);
    }
    Ok(side)
}

/// The media type of a JPEG, PNG or WebP file, from its first bytes.
fn media_type(bytes: &[u8]) -> Option<&'static str> {
    match image::guess_format(bytes).ok()? {
        ImageFormat::Jpeg => Some("image/jpeg"),
        ImageFormat::Png => Some("image/png"),
        ImageFormat::WebP => Some("image/webp"),
        _ => None,
    }
}

/// The image at most `side` pixels on its longer side (never enlarged), as a JPEG.
fn thumbnail(bytes: &[u8], side: u32, limits: DecodeLimits) -> Result<Vec<u8>, ApiError> {
    let img = decode_image(bytes, limits)?;
    let (w, h) = img.dimensions();
    let img = if w.max(h) > side {
        image::DynamicImage::ImageRgb8(img)
            .thumbnail(side, side)
            .to_rgb8()
    } else {
        img
    };
    let mut out = Vec::new();
    JpegEncoder::new_with_quality(&mut out, THUMBNAIL_QUALITY)
        .encode_image(&img)
        .map_err(|e| ApiError::internal(format!("encoding a thumbnail: {e}")))?;
    Ok(out)
}

/// `GET /v1/images/{id}`: 403 unless `[ui] serve_images`; 404 for anything but a row of
/// the loaded database, or when that row's file cannot be read.
pub async fn image(
    State(st): State<AppState>,
    Path(id): Path<String>,
    req: Request,
) -> Result<Response, ApiError> {
    if !st.config.ui.serve_images {
        return Err(ApiError::new(
            StatusCode::FORBIDDEN,
            "images_disabled",
            "database images are not served: set serve_images = true in the [ui] section of \
             the configuration (or VGLOC_UI_SERVE_IMAGES=true)",
        ));
    }
    let side = max_side(req.uri().query())?;
    let svc = st.service()?;
    let (row, recorded) = {
        let db = svc.db();
        // An in-RAM database's rows directly (no copy of every record per thumbnail); an
        // engine's collection through the store's record list.
        match db.as_in_ram() {
            Some(ram) => {
                let row = row_of(&id, ram.meta.records.len())?;
                (row, ram.meta.records[row].path.clone())
            }
            None => {
                let all = db.all_records().map_err(search_error)?;
                let row = row_of(&id, all.len())?;
                (row, all[row].1.path.clone())
            }
        }
    };
    // A relative recorded path is read from the working directory, else from the
    // database's folder (a database moved together with its images).
    let mut tries: Vec<PathBuf> = vec![recorded.clone()];
    if recorded.is_relative() {
        if let Some(dir) = svc.db_path.parent() {
            tries.push(dir.join(&recorded));
        }
    }
    let admitted = st.backpressure.admit(&st.metrics)?;
    let limits = &st.config.limits;
    let decode_limits = limits.decode();
    let (media, bytes) = st
        .run_blocking((), move || {
            let bytes = tries
                .iter()
                .find_map(|p| std::fs::read(p).ok())
                .ok_or_else(|| {
                    not_found(format!(
                        "the image file of row {row} ({}) cannot be read on the server",
                        recorded.display()
                    ))
                })?;
            let Some(media) = media_type(&bytes) else {
                return Err(not_found(format!(
                    "the file of row {row} ({}) is not a JPEG, PNG or WebP image",
                    recorded.display()
                )));
            };
            Ok((media, bytes))
        })
        .await?;
    let (media, body) = match side {
        None => (media, bytes),
        Some(s) => {
            // A thumbnail decodes the file: charged to the pixel budgets like a query.
            let px = super::super::budget::charge(&[&bytes], limits, None)?;
            let held = st.pixels.hold(px.largest, &st.metrics).await?;
            let jpeg = st
                .run_blocking(held, move || thumbnail(&bytes, s, decode_limits))
                .await?;
            ("image/jpeg", jpeg)
        }
    };
    drop(admitted);
    Ok((
        [
            (header::CONTENT_TYPE, media),
            (header::CACHE_CONTROL, "private, max-age=300"),
            (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
        ],
        body,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_row_numbers_name_rows() {
        assert_eq!(row_of("0", 3).unwrap(), 0);
        assert_eq!(row_of("2", 3).unwrap(), 2);
        for bad in [
            "3",
            "..",
            "/etc/passwd",
            "-1",
            "+1",
            "1.0",
            "",
            "0x1",
            "१",
            "99999999999999999999999",
        ] {
            let e = row_of(bad, 3).unwrap_err();
            assert_eq!(
                (e.status, e.code),
                (StatusCode::NOT_FOUND, "image_not_found"),
                "{bad}"
            );
            assert!(e.message.contains("0 to 2"), "{bad}: {}", e.message);
        }
        assert!(row_of("0", 0).unwrap_err().message.contains("empty"));
    }

    #[test]
    fn max_side_is_bounded() {
        assert_eq!(max_side(None).unwrap(), None);
        assert_eq!(max_side(Some("max_side=64")).unwrap(), Some(64));
        for q in [
            "max_side=0",
            "max_side=1025",
            "max_side=x",
            "max_side=1&max_side=2",
            "side=3",
        ] {
            assert_eq!(
                max_side(Some(q)).unwrap_err().status,
                StatusCode::BAD_REQUEST,
                "{q}"
            );
        }
    }
}
