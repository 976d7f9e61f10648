//! The steps the route handlers share to read a request: which kind of body it has, the
//! image of a raw or multipart body read within the body limit, and the errors of a
//! multipart form.

use super::params::shown;
use crate::server::http::errors::ApiError;
use axum::body::Bytes;
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::{header, HeaderMap, StatusCode};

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

#[cfg(test)]
mod tests {
    use super::*;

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
