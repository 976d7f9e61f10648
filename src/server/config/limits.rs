//! The `[limits]` section of the configuration: what one request, and all of them
//! together, may cost (bytes, pixels, time, slots), its defaults and its checks (its
//! `VGLOC_*` variables are in [`super::env`]).

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// Limits that keep one request, or many, from taking the service down.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest request body (raw image or whole multipart form), in bytes.
    pub max_body_bytes: usize,
    /// Largest image, in pixels (width × height), checked from the header before decoding.
    pub max_image_pixels: u64,
    /// Most scans one JPEG may have, counted before any is decoded (a progressive scan
    /// bomb repeats near-empty scans that each decode the whole image again); over it:
    /// 422 `too_many_scans`.
    pub max_jpeg_scans: u32,
    /// Most pixels the images of one request may decode to together (the frames of a
    /// sequence), read from their headers before any is decoded; over it: 413
    /// `too_many_pixels`. At least `max_image_pixels`.
    pub max_request_pixels: u64,
    /// Most decoded pixels held by all requests at once (a weighted semaphore: a request
    /// waits, within its timeout, until its largest image fits). Bounds the decoding memory
    /// of the server at about 3 bytes per pixel. At least `max_image_pixels`.
    pub max_inflight_pixels: u64,
    /// Wall-clock budget of one request, upload included, in milliseconds.
    pub request_timeout_ms: u64,
    /// Images decoded and described at the same time (0: one per CPU core).
    pub max_concurrent: usize,
    /// Requests admitted on top of `max_concurrent` that wait (or upload) for a slot;
    /// past `max_concurrent + queue` a request gets 429 at once.
    pub queue: usize,
    /// Candidates returned when the request has no `k`.
    pub default_k: usize,
    /// Largest `k` a request may ask for (larger: 400).
    pub max_k: usize,
    /// Most `frame` parts one `POST /localize-seq` may send (more: 400).
    pub max_seq_frames: usize,
}

impl Default for Limits {
    fn default() -> Self {
        let image = crate::query::DEFAULT_MAX_PIXELS;
        Limits {
            max_body_bytes: 16 << 20,
            max_image_pixels: image,
            max_jpeg_scans: crate::query::DEFAULT_MAX_SCANS,
            max_request_pixels: 4 * image,
            max_inflight_pixels: 2 * image,
            request_timeout_ms: 30_000,
            max_concurrent: 0,
            queue: 32,
            default_k: 10,
            max_k: 100,
            max_seq_frames: 16,
        }
    }
}

/// Largest `max_inflight_pixels`: the semaphore counts pixels in `u32` permits.
const MAX_INFLIGHT: u64 = u32::MAX as u64;

impl Limits {
    /// Checks ranges; the error names the key.
    pub fn validate(&self) -> Result<()> {
        if self.max_body_bytes == 0 {
            bail!("limits.max_body_bytes must be at least 1");
        }
        if self.max_image_pixels == 0 {
            bail!("limits.max_image_pixels must be at least 1");
        }
        if self.max_jpeg_scans == 0 {
            bail!("limits.max_jpeg_scans must be at least 1 (a baseline JPEG has one scan)");
        }
        for (key, v) in [
            ("max_request_pixels", self.max_request_pixels),
            ("max_inflight_pixels", self.max_inflight_pixels),
        ] {
            if v < self.max_image_pixels {
                bail!(
                    "limits.{key} = {v} is below limits.max_image_pixels = {}: an image the \
                     server accepts could never be decoded; raise it or lower max_image_pixels",
                    self.max_image_pixels
                );
            }
        }
        if self.max_inflight_pixels > MAX_INFLIGHT {
            bail!(
                "limits.max_inflight_pixels must be at most {MAX_INFLIGHT} (got {})",
                self.max_inflight_pixels
            );
        }
        if self.request_timeout_ms == 0 {
            bail!("limits.request_timeout_ms must be at least 1");
        }
        if self.max_k == 0 || self.max_k > 100_000 {
            bail!(
                "limits.max_k must be between 1 and 100000 (got {})",
                self.max_k
            );
        }
        if self.max_seq_frames == 0 || self.max_seq_frames > 1024 {
            bail!(
                "limits.max_seq_frames must be between 1 and 1024 (got {})",
                self.max_seq_frames
            );
        }
        if self.default_k == 0 || self.default_k > self.max_k {
            bail!(
                "limits.default_k must be between 1 and limits.max_k = {} (got {})",
                self.max_k,
                self.default_k
            );
        }
        Ok(())
    }

    /// `max_concurrent` with 0 resolved to the number of CPU cores.
    pub fn concurrency(&self) -> usize {
        if self.max_concurrent > 0 {
            self.max_concurrent
        } else {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        }
    }

    /// What decoding one image of a request may cost.
    pub fn decode(&self) -> crate::query::DecodeLimits {
        crate::query::DecodeLimits {
            max_pixels: self.max_image_pixels,
            max_scans: self.max_jpeg_scans,
        }
    }

    /// The request budget.
    pub fn timeout(&self) -> std::time::Duration {
        std::time::Duration::from_millis(self.request_timeout_ms)
    }
}
