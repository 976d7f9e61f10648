//! Backpressure: two semaphores: *admission* (`max_concurrent + queue` slots, taken before the body is
//! read, refused with 429 when none is free) and *extraction* (`max_concurrent` slots, taken
//! after the upload, awaited). Admitting before the upload bounds the memory of buffered
//! bodies to `(max_concurrent + queue) × max_body_bytes` and refuses an overloaded request
//! before its bytes are received.

use super::errors::ApiError;
use super::metrics::{GaugeGuard, Metrics};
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

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::StatusCode;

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
}
