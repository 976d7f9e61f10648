//! PNG decoding straight to 8-bit RGB, a row at a time: a 16-bit RGBA image would
//! otherwise be decoded whole at 8 bytes per pixel and then converted (a 40 MP one: 320 MB
//! plus the 120 MB RGB copy). Here the only whole-image buffer is the RGB result, 3 bytes
//! per pixel, whatever the PNG's colour type and depth; interlaced (Adam7) passes are
//! converted row by row too, then spread into place.

use super::decode::DecodeError;
use image::RgbImage;
use png::{BitDepth, ColorType, InterlaceInfo, Transformations};

fn corrupt(e: impl std::fmt::Display) -> DecodeError {
    DecodeError::Corrupt(e.to_string())
}

/// Writes the RGB of `row` (8-bit samples of `color`) into `out` (3 bytes per pixel).
/// Alpha is dropped and grey is replicated, as `DynamicImage::into_rgb8` does.
fn row_to_rgb(row: &[u8], color: ColorType, out: &mut [u8]) -> Result<(), DecodeError> {
    let pixels = out.len() / 3;
    let per = match color {
        ColorType::Grayscale => 1,
        ColorType::GrayscaleAlpha => 2,
        ColorType::Rgb => 3,
        ColorType::Rgba => 4,
        ColorType::Indexed => return Err(corrupt("palette left unexpanded")),
    };
    if row.len() < pixels * per {
        return Err(corrupt("a PNG row is shorter than the image width"));
    }
    for (px, o) in row.chunks_exact(per).zip(out.chunks_exact_mut(3)) {
        if per < 3 {
            o.fill(px[0]);
        } else {
            o.copy_from_slice(&px[..3]);
        }
    }
    Ok(())
}

/// Decodes PNG `bytes` of `width` × `height` pixels (read from the header by the caller)
/// to RGB; the decoder itself may allocate at most `max_alloc` bytes besides the result.
pub fn decode_png_rgb(
    bytes: &[u8],
    width: u32,
    height: u32,
    max_alloc: usize,
) -> Result<RgbImage, DecodeError> {
    let mut dec = png::Decoder::new_with_limits(
        std::io::Cursor::new(bytes),
        png::Limits { bytes: max_alloc },
    );
    // Palette and low depths expanded, 16 bits stripped to 8: rows of 1 to 4 bytes a pixel.
    dec.set_transformations(Transformations::normalize_to_color8());
    let mut reader = dec.read_info().map_err(corrupt)?;
    let (color, depth) = reader.output_color_type();
    if depth != BitDepth::Eight {
        return Err(corrupt(format!("unexpected PNG output depth {depth:?}")));
    }
    let info = reader.info();
    if (info.width, info.height) != (width, height) {
        return Err(corrupt("the PNG header changed between reads"));
    }
    let stride = width as usize * 3;
    let mut rgb = vec![0u8; stride * height as usize];
    let mut pass_rgb = Vec::new();
    let mut rows = 0usize;
    while let Some(row) = reader.next_interlaced_row().map_err(corrupt)? {
        match row.interlace() {
            InterlaceInfo::Null(_) => {
                let at = rows * stride;
                let out = rgb
                    .get_mut(at..at + stride)
                    .ok_or_else(|| corrupt("more PNG rows than the image height"))?;
                row_to_rgb(row.data(), color, out)?;
            }
            InterlaceInfo::Adam7(a) => {
                let a = *a;
                // The pass's row holds its own (fewer) pixels, 8 bits per sample.
                pass_rgb.resize(row.data().len() / color.samples() * 3, 0);
                row_to_rgb(row.data(), color, &mut pass_rgb)?;
                png::expand_interlaced_row(&mut rgb, stride, &pass_rgb, &a, 24);
            }
        }
        rows += 1;
        // A large PNG takes a while: a cancelled request stops it between row batches.
        if rows.is_multiple_of(64) {
            super::cancel::check()?;
        }
    }
    // A truncated image data stream fails in `next_interlaced_row`; the row count is a
    // second check that every line arrived.
    if !reader.info().interlaced && rows != height as usize {
        return Err(corrupt(format!(
            "the PNG has {rows} rows of its {height}: truncated file or upload?"
        )));
    }
    RgbImage::from_raw(width, height, rgb).ok_or_else(|| corrupt("PNG buffer size"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{DynamicImage, ImageBuffer, Rgba};

    fn encode(img: &DynamicImage) -> Vec<u8> {
        let mut out = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn every_colour_type_decodes_as_the_image_crate_does() {
        let rgba16: ImageBuffer<Rgba<u16>, Vec<u16>> = ImageBuffer::from_fn(37, 23, |x, y| {
            Rgba([(x * 1771) as u16, (y * 2851) as u16, 40000, (x * y) as u16])
        });
        let base = DynamicImage::ImageRgba16(rgba16);
        for img in [
            base.clone(),
            DynamicImage::ImageRgb8(base.to_rgb8()),
            DynamicImage::ImageRgba8(base.to_rgba8()),
            DynamicImage::ImageLuma8(base.to_luma8()),
            DynamicImage::ImageLumaA8(base.to_luma_alpha8()),
            DynamicImage::ImageLuma16(base.to_luma16()),
            DynamicImage::ImageRgb16(base.to_rgb16()),
        ] {
            let bytes = encode(&img);
            let ours = decode_png_rgb(&bytes, 37, 23, 1 << 20).unwrap();
            let theirs = image::load_from_memory(&bytes).unwrap().into_rgb8();
            // 16-bit samples: the high byte here, rounding in the image crate (±1).
            let worst = worst_difference(&ours, &theirs);
            assert!(worst <= 1, "{:?}: differs by {worst}", img.color());
        }
    }

    /// The largest difference of one sample between two images of one size.
    fn worst_difference(a: &RgbImage, b: &RgbImage) -> u8 {
        a.as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(x, y)| x.abs_diff(*y))
            .max()
            .unwrap_or(0)
    }

    #[test]
    fn truncated_pngs_are_refused() {
        let img = DynamicImage::ImageRgb8(RgbImage::from_fn(64, 64, |x, y| {
            image::Rgb([(x * 3) as u8, (y * 5) as u8, (x ^ y) as u8])
        }));
        let bytes = encode(&img);
        for cut in [bytes.len() / 2, bytes.len() - 20] {
            assert!(
                decode_png_rgb(&bytes[..cut], 64, 64, 1 << 20).is_err(),
                "cut {cut}"
            );
        }
    }

    #[test]
    fn adam7_pngs_decode_as_the_image_crate_does() {
        // libpng's own test image is interlaced; the encoders here write no Adam7.
        let path = std::path::Path::new("/usr/share/doc/libpng-dev/examples/pngtest.png");
        let Ok(bytes) = std::fs::read(path) else {
            eprintln!("SKIP: {} absent (install libpng-dev)", path.display());
            return;
        };
        let theirs = image::load_from_memory(&bytes).unwrap().into_rgb8();
        let (w, h) = theirs.dimensions();
        let ours = decode_png_rgb(&bytes, w, h, 1 << 24).unwrap();
        let worst = worst_difference(&ours, &theirs);
        assert!(worst <= 1, "differs by {worst}");
    }
}
