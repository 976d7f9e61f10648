//! Resizing of decoded images, for the preprocessing and the test-time crops alike:
//! `fast_image_resize`'s SIMD convolution (AVX2 or SSE4.1, picked at run time), bilinear
//! with antialiasing: the triangle kernel widened by the scale factor when shrinking, as
//! `image`'s `FilterType::Triangle` and Pillow's `BILINEAR` do. Samples differ from
//! `image`'s by rounding only (fixed-point arithmetic): see the test below.

use fast_image_resize::{FilterType, ResizeAlg, ResizeOptions, Resizer};
use image::RgbImage;

/// `img` resized to `width × height` (bilinear, antialiased); a copy when it already has
/// that size, an empty image for a zero side.
pub fn resize_rgb(img: &RgbImage, width: u32, height: u32) -> RgbImage {
    if img.dimensions() == (width, height) {
        return img.clone();
    }
    let mut out = RgbImage::new(width, height);
    if width == 0 || height == 0 || img.width() == 0 || img.height() == 0 {
        return out;
    }
    let options = ResizeOptions::new().resize_alg(ResizeAlg::Convolution(FilterType::Bilinear));
    // The only errors are a pixel type mismatch or a zero side, both excluded above; the
    // scalar resizer stays as a fallback rather than a panic.
    if Resizer::new().resize(img, &mut out, &options).is_err() {
        return image::imageops::resize(img, width, height, image::imageops::FilterType::Triangle);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A picture with edges and gradients: what a resizer can get wrong.
    fn picture(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let edge = if (x / 37 + y / 23) % 2 == 0 { 40 } else { 210 };
            image::Rgb([edge, (x * 255 / w) as u8, ((x ^ y) & 0xFF) as u8])
        })
    }

    #[test]
    fn matches_the_image_crates_triangle_filter_up_to_rounding() {
        for (src, dst) in [
            ((1000, 750), (320, 240)),
            ((333, 250), (320, 240)),
            ((64, 48), (160, 120)),
        ] {
            let img = picture(src.0, src.1);
            let ours = resize_rgb(&img, dst.0, dst.1);
            let theirs =
                image::imageops::resize(&img, dst.0, dst.1, image::imageops::FilterType::Triangle);
            assert_eq!(ours.dimensions(), theirs.dimensions());
            let diffs: Vec<u8> = ours
                .as_raw()
                .iter()
                .zip(theirs.as_raw())
                .map(|(a, b)| a.abs_diff(*b))
                .collect();
            let mean = diffs.iter().map(|&d| d as f64).sum::<f64>() / diffs.len() as f64;
            let worst = *diffs.iter().max().unwrap();
            // Measured: mean 0.3–0.5, worst 1–3 of 255 (edge pixels of the kernel).
            assert!(
                mean < 1.0 && worst <= 8,
                "{src:?}→{dst:?}: mean {mean:.2}, worst {worst}"
            );
        }
    }

    #[test]
    fn same_size_and_zero_sides() {
        let img = picture(5, 4);
        assert_eq!(resize_rgb(&img, 5, 4), img);
        assert_eq!(resize_rgb(&img, 0, 4).dimensions(), (0, 4));
        assert_eq!(resize_rgb(&RgbImage::new(0, 0), 3, 2).dimensions(), (3, 2));
    }
}
