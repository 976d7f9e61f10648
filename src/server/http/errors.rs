//! The one error shape of the service, `{"error":{"code":"...","message":"..."}}`, the
//! mapping of decoding failures onto it, and a middleware step that rewrites any other
//! error response (axum's own 405, a panic's 500...) into it.

use crate::query::DecodeError;
use axum::body::Body;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// An error answer: a status, a stable machine-readable code and a human message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ApiError {
    /// HTTP status.
    pub status: StatusCode,
    /// Stable code clients can branch on (documented in `openapi.yaml`).
    pub code: &'static str,
    /// What went wrong and, where possible, how to fix it.
    pub message: String,
    /// Seconds for a `Retry-After` header (429, 503).
    pub retry_after: Option<u32>,
    /// Adds `WWW-Authenticate: Bearer` (401).
    pub bearer_challenge: bool,
}

#[derive(Serialize)]
struct Envelope<'a> {
    error: ErrorFields<'a>,
}

#[derive(Serialize)]
struct ErrorFields<'a> {
    code: &'a str,
    message: &'a str,
}

impl ApiError {
    /// An error with `status`, `code` and `message`.
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        ApiError {
            status,
            code,
            message: message.into(),
            retry_after: None,
            bearer_challenge: false,
        }
    }

    /// 400 for a query parameter out of range or malformed.
    pub fn bad_param(message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "invalid_parameter", message)
    }

    /// 429: every admission slot is taken.
    pub fn overloaded(slots: usize) -> Self {
        ApiError {
            retry_after: Some(1),
            ..Self::new(
                StatusCode::TOO_MANY_REQUESTS,
                "overloaded",
                format!("all {slots} request slots (limits.max_concurrent + limits.queue) are busy; retry later"),
            )
        }
    }

    /// 401 with `WWW-Authenticate: Bearer`: no or a wrong admin token.
    pub fn unauthorized(message: impl Into<String>) -> Self {
        ApiError {
            bearer_challenge: true,
            ..Self::new(StatusCode::UNAUTHORIZED, "unauthorized", message)
        }
    }

    /// 503 while the model and database load, or while the server drains.
    pub fn not_ready(message: impl Into<String>) -> Self {
        ApiError {
            retry_after: Some(1),
            ..Self::new(StatusCode::SERVICE_UNAVAILABLE, "not_ready", message)
        }
    }

    /// 504: the request ran past `limits.request_timeout_ms`.
    pub fn timeout(ms: u64) -> Self {
        Self::new(
            StatusCode::GATEWAY_TIMEOUT,
            "timeout",
            format!("the request took longer than limits.request_timeout_ms = {ms} ms"),
        )
    }

    /// 500; the detail goes to the log, not to the client.
    pub fn internal(detail: impl std::fmt::Display) -> Self {
        tracing::error!("internal error: {detail}");
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "internal error; see the server log",
        )
    }

    /// The JSON body alone.
    pub fn body(&self) -> String {
        serde_json::to_string(&Envelope {
            error: ErrorFields {
                code: self.code,
                message: &self.message,
            },
        })
        .expect("strings serialize")
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut r = (
            self.status,
            [(header::CONTENT_TYPE, "application/json")],
            self.body(),
        )
            .into_response();
        if let Some(s) = self.retry_after {
            r.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        if self.bearer_challenge {
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                HeaderValue::from_static("Bearer realm=\"vgloc\""),
            );
        }
        r
    }
}

impl From<DecodeError> for ApiError {
    /// Each decoding failure has its own status and code, so that clients can tell
    /// "send something" from "send another format", "send it smaller" and "it is broken".
    fn from(e: DecodeError) -> Self {
        let (status, code) = match &e {
            DecodeError::Empty => (StatusCode::BAD_REQUEST, "empty_body"),
            DecodeError::UnknownFormat => (
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported_image_format",
            ),
            DecodeError::TooLarge { .. } | DecodeError::SideTooLong { .. } => {
                (StatusCode::PAYLOAD_TOO_LARGE, "image_too_large")
            }
            DecodeError::TooManyScans { .. } => {
                (StatusCode::UNPROCESSABLE_ENTITY, "too_many_scans")
            }
            DecodeError::Corrupt(_) => (StatusCode::UNPROCESSABLE_ENTITY, "corrupt_image"),
            // Seen only by a request that already timed out or went away.
            DecodeError::Cancelled => (StatusCode::SERVICE_UNAVAILABLE, "cancelled"),
        };
        let mut message = e.to_string();
        match e {
            DecodeError::TooLarge { .. } => message.push_str(" (limits.max_image_pixels)"),
            DecodeError::TooManyScans { .. } => message.push_str(" (limits.max_jpeg_scans)"),
            _ => {}
        }
        Self::new(status, code, message)
    }
}

/// The code used for an error response that did not come from [`ApiError`].
fn code_for(status: StatusCode) -> &'static str {
    match status {
        StatusCode::BAD_REQUEST => "bad_request",
        StatusCode::UNAUTHORIZED => "unauthorized",
        StatusCode::NOT_FOUND => "not_found",
        StatusCode::METHOD_NOT_ALLOWED => "method_not_allowed",
        StatusCode::PAYLOAD_TOO_LARGE => "payload_too_large",
        StatusCode::UNSUPPORTED_MEDIA_TYPE => "unsupported_media_type",
        StatusCode::REQUEST_TIMEOUT | StatusCode::GATEWAY_TIMEOUT => "timeout",
        StatusCode::SERVICE_UNAVAILABLE => "not_ready",
        s if s.is_server_error() => "internal",
        _ => "error",
    }
}

/// Rewrites an error response whose body is not JSON into the error envelope, keeping its
/// status and headers (such as `Allow` on a 405). Bodies are small here: framework errors.
pub async fn ensure_json(resp: Response) -> Response {
    let status = resp.status();
    let is_json = resp
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.starts_with("application/json"));
    if !(status.is_client_error() || status.is_server_error()) || is_json {
        return resp;
    }
    let (mut parts, body) = resp.into_parts();
    let text = axum::body::to_bytes(body, 4096)
        .await
        .ok()
        .and_then(|b| String::from_utf8(b.to_vec()).ok())
        .filter(|t| !t.trim().is_empty())
        .unwrap_or_else(|| status.canonical_reason().unwrap_or("error").to_string());
    let mut message = text.trim().to_string();
    if let Some(allow) = parts
        .headers
        .get(header::ALLOW)
        .and_then(|v| v.to_str().ok())
    {
        message = format!("{message}; this path accepts {allow}");
    }
    let err = ApiError::new(status, code_for(status), message);
    parts.headers.remove(header::CONTENT_LENGTH);
    parts.headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    Response::from_parts(parts, Body::from(err.body()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decode_errors_have_distinct_statuses_and_codes() {
        let all = [
            DecodeError::Empty,
            DecodeError::UnknownFormat,
            DecodeError::TooLarge {
                width: 9,
                height: 9,
                max: 1,
            },
            DecodeError::TooManyScans { scans: 9, max: 1 },
            DecodeError::Corrupt("x".into()),
        ];
        let mapped: Vec<ApiError> = all.into_iter().map(ApiError::from).collect();
        let scans: serde_json::Value = serde_json::from_str(&mapped[3].body()).unwrap();
        assert_eq!(scans["error"]["code"], "too_many_scans");
        let msg = scans["error"]["message"].as_str().unwrap();
        assert!(
            msg.contains("9 scans") && msg.contains("limits.max_jpeg_scans"),
            "{msg}"
        );
        for (i, a) in mapped.iter().enumerate() {
            assert!(a.status.is_client_error());
            for b in &mapped[i + 1..] {
                assert_ne!((a.status, a.code), (b.status, b.code));
            }
        }
        let v: serde_json::Value = serde_json::from_str(&mapped[2].body()).unwrap();
        assert_eq!(v["error"]["code"], "image_too_large");
        assert!(v["error"]["message"]
            .as_str()
            .unwrap()
            .contains("max_image_pixels"));
    }

    #[tokio::test]
    async fn plain_error_responses_become_json() {
        let plain = (
            StatusCode::METHOD_NOT_ALLOWED,
            [(header::ALLOW, "POST")],
            "nope",
        )
            .into_response();
        let r = ensure_json(plain).await;
        assert_eq!(r.status(), StatusCode::METHOD_NOT_ALLOWED);
        assert_eq!(r.headers()[header::ALLOW], "POST");
        let b = axum::body::to_bytes(r.into_body(), 1 << 16).await.unwrap();
        let v: serde_json::Value = serde_json::from_slice(&b).unwrap();
        assert_eq!(v["error"]["code"], "method_not_allowed");
        assert_eq!(v["error"]["message"], "nope; this path accepts POST");
        let ok = ensure_json(StatusCode::OK.into_response()).await;
        assert_eq!(ok.status(), StatusCode::OK);
    }
}
