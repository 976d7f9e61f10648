//! The decoded-pixel budget of one request (`limits.max_request_pixels`): the sum over its
//! images at the size they will be decoded to (a large JPEG at reduced scale), read from
//! their headers before any is decoded. Across requests the pixels are
//! held against [`crate::server::http::pixel_budget::PixelBudget`].

use crate::query::{decoded_size, DecodeTarget};
use crate::server::config::Limits;
use crate::server::http::errors::ApiError;
use axum::http::StatusCode;

/// The pixels one request's images declare.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestPixels {
    /// All images together (what `max_request_pixels` bounds).
    pub total: u64,
    /// The largest image (what the request holds decoded at once).
    pub largest: u64,
    /// Some image is a heavy decode ([`crate::query::DecodePlan::heavy`]): the request
    /// takes the heavy lane of the extraction slots.
    pub heavy: bool,
}

/// Reads the size of every image from its header (each checked as decoding checks it,
/// up to `limits.max_image_pixels` declared and `limits.max_jpeg_scans`; an error names the 1-based image when there
/// are several), counts the pixels each holds decoded for `target`
/// ([`crate::query::decoded_size`]: a baseline JPEG at least twice `target` at 1/2, 1/4
/// or 1/8),
/// and refuses a request over `limits.max_request_pixels` with 413 `too_many_pixels`.
/// Decodes nothing.
pub fn charge<B: AsRef<[u8]>>(
    images: &[B],
    limits: &Limits,
    target: Option<DecodeTarget>,
) -> Result<RequestPixels, ApiError> {
    let mut px = RequestPixels {
        total: 0,
        largest: 0,
        heavy: false,
    };
    for (i, b) in images.iter().enumerate() {
        let plan = decoded_size(b.as_ref(), limits.decode(), target).map_err(|e| {
            let mut err = ApiError::from(e);
            if images.len() > 1 {
                err.message = format!("frame {} of {}: {}", i + 1, images.len(), err.message);
            }
            err
        })?;
        px.total += plan.held;
        px.largest = px.largest.max(plan.held);
        px.heavy |= plan.heavy;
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
        let px = charge(&[png(10, 10), png(5, 10)], &limits, None).unwrap();
        assert_eq!(
            px,
            RequestPixels {
                total: 150,
                largest: 100,
                heavy: false
            }
        );
        let e = charge(&[png(10, 10), png(10, 10), png(10, 6)], &limits, None).unwrap_err();
        assert_eq!(
            (e.status, e.code),
            (StatusCode::PAYLOAD_TOO_LARGE, "too_many_pixels")
        );
        assert!(
            e.message.contains("260 pixels") && e.message.contains("250"),
            "{}",
            e.message
        );
        let e = charge(&[png(10, 10), png(11, 10)], &limits, None).unwrap_err();
        assert_eq!(e.code, "image_too_large");
        assert!(e.message.starts_with("frame 2 of 2"), "{}", e.message);
    }

    fn jpeg(w: u32, h: u32, progressive: bool) -> Vec<u8> {
        let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 80)
            .encode_image(&img)
            .unwrap();
        if progressive {
            // The frame header's marker is all that tells the budget (SOF0 → SOF2).
            let sof = out.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
            out[sof + 1] = 0xC2;
        }
        out
    }

    #[test]
    fn a_large_jpeg_is_charged_the_reduced_size_it_decodes_to() {
        // Issue 23: a 2000 × 1600 JPEG for a 240 × 320 input decodes at 1/4 (500 × 400);
        // it was charged its 3.2 MP and refused by a 1 MP request budget.
        let limits = Limits {
            max_request_pixels: 1_000_000,
            ..Limits::default()
        };
        let target = Some(DecodeTarget {
            width: 320,
            height: 240,
        });
        let px = charge(&[jpeg(2000, 1600, false)], &limits, target).unwrap();
        assert_eq!(px.total, 500 * 400);
        // Without a target (thumbnails) it decodes in full: charged in full.
        let e = charge(&[jpeg(2000, 1600, false)], &limits, None).unwrap_err();
        assert_eq!(e.code, "too_many_pixels");
        // A progressive one holds its full-size coefficients: charged in full.
        let e = charge(&[jpeg(2000, 1600, true)], &limits, target).unwrap_err();
        assert_eq!(e.code, "too_many_pixels");
    }
}
