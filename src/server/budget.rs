//! The decoded-pixel budgets: per request (`limits.max_request_pixels`, the sum over its
//! images, read from their headers before any is decoded) and across requests
//! (`limits.max_inflight_pixels`, a weighted semaphore that a request holds, from before
//! it decodes until it is done, for the pixels it holds decoded at once: its largest
//! image, since frames are decoded and reduced to the model's input one at a time).
//!
//! Decoding memory is then bounded by configuration, not by traffic: about
//! `3 B × max_inflight_pixels` of RGB (plus a transient RGBA or grey copy of a WebP or
//! JPEG image being converted), whatever the number of requests.

use super::errors::ApiError;
use super::limits_config::Limits;
use super::metrics::Metrics;
use crate::query::image_size;
use axum::http::StatusCode;
use prometheus::IntGauge;
use std::sync::Arc;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The pixels one request's images declare.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestPixels {
    /// All images together (what `max_request_pixels` bounds).
    pub total: u64,
    /// The largest image (what the request holds decoded at once).
    pub largest: u64,
}

/// Reads the size of every image from its header (each checked as decoding checks it,
/// up to `limits.max_image_pixels`; an error names the 1-based image when there are
/// several) and refuses a request over `limits.max_request_pixels` with 413
/// `too_many_pixels`. Decodes nothing.
pub fn charge<B: AsRef<[u8]>>(images: &[B], limits: &Limits) -> Result<RequestPixels, ApiError> {
    let mut px = RequestPixels {
        total: 0,
        largest: 0,
    };
    for (i, b) in images.iter().enumerate() {
        let (_, w, h) = image_size(b.as_ref(), limits.max_image_pixels).map_err(|e| {
            let mut err = ApiError::from(e);
            if images.len() > 1 {
                err.message = format!("frame {} of {}: {}", i + 1, images.len(), err.message);
            }
            err
        })?;
        let n = w as u64 * h as u64;
        px.total += n;
        px.largest = px.largest.max(n);
    }
    if px.total > limits.max_request_pixels {
        return Err(ApiError::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_many_pixels",
            format!(
                "the {} image(s) of this request decode to {} pixels together, over \
                 limits.max_request_pixels = {}; send fewer or smaller images",
                images.len(),
                px.total,
                limits.max_request_pixels
            ),
        ));
    }
    Ok(px)
}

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
    /// A budget of `max` pixels (at most `u32::MAX`, checked by [`Limits::validate`]).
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

    fn png(w: u32, h: u32) -> Vec<u8> {
        let mut out = Vec::new();
        image::RgbImage::new(w, h)
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn a_request_is_charged_its_images_total_and_refused_past_the_limit() {
        let limits = Limits {
            max_image_pixels: 100,
            max_request_pixels: 250,
            ..Limits::default()
        };
        let px = charge(&[png(10, 10), png(5, 10)], &limits).unwrap();
        assert_eq!(
            px,
            RequestPixels {
                total: 150,
                largest: 100
            }
        );
        let e = charge(&[png(10, 10), png(10, 10), png(10, 6)], &limits).unwrap_err();
        assert_eq!(
            (e.status, e.code),
            (StatusCode::PAYLOAD_TOO_LARGE, "too_many_pixels")
        );
        assert!(
            e.message.contains("260 pixels") && e.message.contains("250"),
            "{}",
            e.message
        );
        let e = charge(&[png(10, 10), png(11, 10)], &limits).unwrap_err();
        assert_eq!(e.code, "image_too_large");
        assert!(e.message.starts_with("frame 2 of 2"), "{}", e.message);
    }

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
