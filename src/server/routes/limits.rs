//! The body limit of a request (`limits.max_body_bytes`): the declared length checked
//! before anything is read, the count kept while the body is read.

use crate::server::http::errors::ApiError;
use axum::body::{Body, Bytes};
use axum::http::{header, HeaderMap, StatusCode};
use http_body_util::BodyExt;

fn too_large(max: usize) -> ApiError {
    ApiError::new(
        StatusCode::PAYLOAD_TOO_LARGE,
        "payload_too_large",
        format!("request body exceeds limits.max_body_bytes = {max} bytes"),
    )
}

/// Refuses at once a body whose declared `Content-Length` is over `max` (nothing is read).
pub fn check_declared_length(headers: &HeaderMap, max: usize) -> Result<(), ApiError> {
    let Some(v) = headers.get(header::CONTENT_LENGTH) else {
        return Ok(());
    };
    let len = v
        .to_str()
        .ok()
        .and_then(|s| s.trim().parse::<u64>().ok())
        .ok_or_else(|| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "bad_request",
                "Content-Length is not a number",
            )
        })?;
    if len > max as u64 {
        return Err(too_large(max));
    }
    Ok(())
}

/// Reads the whole body, failing with 413 as soon as it passes `max` bytes (a chunked body
/// has no declared length, so the count is kept while reading).
pub async fn read_limited(body: Body, max: usize) -> Result<Bytes, ApiError> {
    let mut body = body;
    let mut buf: Vec<u8> = Vec::new();
    while let Some(frame) = body.frame().await {
        let frame = frame.map_err(|e| {
            ApiError::new(
                StatusCode::BAD_REQUEST,
                "body_read_error",
                format!("reading the request body failed: {e}"),
            )
        })?;
        if let Ok(data) = frame.into_data() {
            if buf.len() + data.len() > max {
                return Err(too_large(max));
            }
            buf.extend_from_slice(&data);
        }
    }
    Ok(Bytes::from(buf))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn bodies_over_the_limit_are_refused() {
        assert_eq!(
            read_limited(Body::from(vec![1u8; 10]), 10)
                .await
                .unwrap()
                .len(),
            10
        );
        let e = read_limited(Body::from(vec![1u8; 11]), 10)
            .await
            .unwrap_err();
        assert_eq!(e.status, StatusCode::PAYLOAD_TOO_LARGE);
        let mut h = HeaderMap::new();
        h.insert(header::CONTENT_LENGTH, "11".parse().unwrap());
        assert!(check_declared_length(&h, 10).is_err());
        assert!(check_declared_length(&h, 11).is_ok());
    }
}
