//! Backpressure: two semaphores: *admission* (`max_concurrent + queue` slots, taken before the body is
//! read, refused with 429 when none is free) and *extraction* (`max_concurrent` slots, taken
//! after the upload, awaited). Admitting before the upload bounds the memory of buffered
//! bodies to `(max_concurrent + queue) × max_body_bytes` and refuses an overloaded request
//! before its bytes are received.
//!
//! A *heavy lane* sits in front of extraction: a request whose decode costs far more than
//! its pixels say (a progressive JPEG with more scans than encoders write, up to
//! `limits.max_jpeg_scans`) first takes one of `max_concurrent − 1` heavy slots (at least
//! one), so however many such uploads arrive, one extraction slot and its core stay free
//! for ordinary photos.

use super::errors::ApiError;
use super::metrics::{GaugeGuard, Metrics};
use std::sync::Arc;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The semaphores.
pub struct Backpressure {
    admission: Arc<Semaphore>,
    extraction: Arc<Semaphore>,
    heavy: Arc<Semaphore>,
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
    _heavy: Option<OwnedSemaphorePermit>,
    _gauge: GaugeGuard,
}

impl Backpressure {
    /// `concurrency` extractions at once, `queue` more admitted and waiting.
    pub fn new(concurrency: usize, queue: usize) -> Self {
        let concurrency = concurrency.max(1);
        Backpressure {
            admission: Arc::new(Semaphore::new(concurrency + queue)),
            extraction: Arc::new(Semaphore::new(concurrency)),
            heavy: Arc::new(Semaphore::new((concurrency - 1).max(1))),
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
    /// timeout bounds the wait), for a `heavy` decode first for a heavy slot.
    pub async fn extraction_slot(
        &self,
        metrics: &Metrics,
        heavy: bool,
    ) -> Result<Extracting, ApiError> {
        let heavy = if heavy {
            let p = self.heavy.clone().acquire_owned().await;
            Some(p.map_err(ApiError::internal)?)
        } else {
            None
        };
        let p = self
            .extraction
            .clone()
            .acquire_owned()
            .await
            .map_err(ApiError::internal)?;
        Ok(Extracting {
            _permit: p,
            _heavy: heavy,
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
        let x = bp.extraction_slot(&m, false).await.unwrap();
        assert_eq!(m.extracting.get(), 1);
        drop((b, x));
        assert_eq!(m.extracting.get(), 0);
        assert_eq!(m.admitted.get(), 1);
    }

    #[tokio::test]
    async fn heavy_decodes_leave_a_slot_for_the_others() {
        let m = Metrics::new();
        let bp = Backpressure::new(2, 8);
        let h1 = bp.extraction_slot(&m, true).await.unwrap();
        // A second heavy decode waits although an extraction slot is free...
        let wait = tokio::time::timeout(
            std::time::Duration::from_millis(50),
            bp.extraction_slot(&m, true),
        );
        assert!(wait.await.is_err(), "a second heavy decode got in");
        // ...which an ordinary one gets at once.
        let plain = bp.extraction_slot(&m, false).await.unwrap();
        drop(h1);
        drop(plain);
        let _h2 = bp.extraction_slot(&m, true).await.unwrap();
        // One slot in all: the heavy lane is that slot.
        let one = Backpressure::new(1, 0);
        let _only = one.extraction_slot(&m, true).await.unwrap();
    }
}
