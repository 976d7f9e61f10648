//! The decoded-pixel budget across requests (`limits.max_inflight_pixels`): a weighted
//! semaphore that a request holds, from before it decodes until it is done, for the pixels
//! it holds decoded at once: its largest image, since frames are decoded and reduced to the
//! model's input one at a time. (The budget of one request, `limits.max_request_pixels`, is
//! checked by the routes: `server/routes/budget.rs`.)
//!
//! Decoding memory is then bounded by configuration, not by traffic: about
//! `3 B × max_inflight_pixels` of RGB (plus a transient RGBA or grey copy of a WebP or
//! JPEG image being converted), whatever the number of requests.

use super::errors::ApiError;
use super::metrics::Metrics;
use axum::http::StatusCode;
use prometheus::IntGauge;
use std::sync::Arc;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The server-wide budget of decoded pixels.
pub struct PixelBudget {
    sem: Arc<Semaphore>,
    max: u64,
}

/// Pixels held against the [`PixelBudget`]; given back when dropped.
pub struct PixelPermit {
    _permit: Option<OwnedSemaphorePermit>,
    pixels: i64,
    gauge: IntGauge,
}

impl Drop for PixelPermit {
    fn drop(&mut self) {
        self.gauge.sub(self.pixels);
    }
}

impl PixelBudget {
    /// A budget of `max` pixels (at most `u32::MAX`, checked by
    /// [`Limits::validate`](crate::server::config::Limits::validate)).
    pub fn new(max: u64) -> Self {
        let max = max.clamp(1, u32::MAX as u64);
        PixelBudget {
            sem: Arc::new(Semaphore::new(max as usize)),
            max,
        }
    }

    /// Waits until `pixels` fit in the budget, and holds them. `pixels` over the whole
    /// budget (which validation rules out for any accepted image) are refused with 413.
    pub async fn hold(&self, pixels: u64, metrics: &Metrics) -> Result<PixelPermit, ApiError> {
        if pixels > self.max {
            return Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "too_many_pixels",
                format!(
                    "an image of {pixels} pixels is over limits.max_inflight_pixels = {}",
                    self.max
                ),
            ));
        }
        let permit = match pixels {
            0 => None,
            n => Some(
                self.sem
                    .clone()
                    .acquire_many_owned(n as u32)
                    .await
                    .map_err(ApiError::internal)?,
            ),
        };
        metrics.decoded_pixels.add(pixels as i64);
        Ok(PixelPermit {
            _permit: permit,
            pixels: pixels as i64,
            gauge: metrics.decoded_pixels.clone(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn holders_wait_for_the_pixels_others_give_back() {
        let m = Metrics::new();
        let budget = Arc::new(PixelBudget::new(100));
        let a = budget.hold(70, &m).await.unwrap();
        assert_eq!(m.decoded_pixels.get(), 70);
        let b2 = budget.clone();
        let m2 = Metrics::new();
        let waiter = tokio::spawn(async move { b2.hold(50, &m2).await.map(|_| ()) });
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        assert!(
            !waiter.is_finished(),
            "50 more pixels fit in 100 with 70 held"
        );
        drop(a);
        assert_eq!(m.decoded_pixels.get(), 0);
        waiter.await.unwrap().unwrap();
        assert_eq!(
            budget.hold(101, &m).await.err().unwrap().code,
            "too_many_pixels"
        );
    }
}
