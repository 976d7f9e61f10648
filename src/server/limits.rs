//! Backpressure and body limits.
//!
//! Two semaphores: *admission* (`max_concurrent + queue` slots, taken before the body is
//! read, refused with 429 when none is free) and *extraction* (`max_concurrent` slots, taken
//! after the upload, awaited). Admitting before the upload bounds the memory of buffered
//! bodies to `(max_concurrent + queue) × max_body_bytes` and refuses an overloaded request
//! before its bytes are received.

use super::errors::ApiError;
use super::metrics::{GaugeGuard, Metrics};
use axum::body::{Body, Bytes};
use axum::http::{header, HeaderMap, StatusCode};
use http_body_util::BodyExt;
use std::sync::Arc;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The two semaphores.
pub struct Backpressure {
    admission: Arc<Semaphore>,
    extraction: Arc<Semaphore>,
    slots: usize,
}

/// An admitted request; gives its slot back when dropped.
pub struct Admitted {
    _permit: OwnedSemaphorePermit,
    _gauge: GaugeGuard,
}

/// A running extraction; gives its slot back when dropped.
pub struct Extracting {
    _permit: OwnedSemaphorePermit,
    _gauge: GaugeGuard,
}

impl Backpressure {
    /// `concurrency` extractions at once, `queue` more admitted and waiting.
    pub fn new(concurrency: usize, queue: usize) -> Self {
        let concurrency = concurrency.max(1);
        Backpressure {
            admission: Arc::new(Semaphore::new(concurrency + queue)),
            extraction: Arc::new(Semaphore::new(concurrency)),
            slots: concurrency + queue,
        }
    }

    /// Admits a request now, or refuses it with 429.
    pub fn admit(&self, metrics: &Metrics) -> Result<Admitted, ApiError> {
        match self.admission.clone().try_acquire_owned() {
            Ok(p) => Ok(Admitted {
                _permit: p,
                _gauge: GaugeGuard::new(&metrics.admitted),
            }),
            Err(_) => Err(ApiError::overloaded(self.slots)),
        }
    }

    /// Waits for an extraction slot (at most `queue` requests wait here; the request
    /// timeout bounds the wait).
    pub async fn extraction_slot(&self, metrics: &Metrics) -> Result<Extracting, ApiError> {
        let p = self
            .extraction
            .clone()
            .acquire_owned()
            .await
            .map_err(ApiError::internal)?;
        Ok(Extracting {
            _permit: p,
            _gauge: GaugeGuard::new(&metrics.extracting),
        })
    }
}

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
    async fn admission_is_bounded_and_slots_come_back() {
        let m = Metrics::new();
        let bp = Backpressure::new(1, 1);
        let a = bp.admit(&m).unwrap();
        let b = bp.admit(&m).unwrap();
        let e = bp.admit(&m).err().unwrap();
        assert_eq!(e.status, StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(m.admitted.get(), 2);
        drop(a);
        let _c = bp.admit(&m).unwrap();
        let x = bp.extraction_slot(&m).await.unwrap();
        assert_eq!(m.extracting.get(), 1);
        drop((b, x));
        assert_eq!(m.extracting.get(), 0);
        assert_eq!(m.admitted.get(), 1);
    }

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
