//! Image decoding with limits: the pixel count is checked from the header before any pixel
//! is decoded, so a decompression bomb costs nothing.

use super::decode_jpeg::{self, DecodeTarget};
use image::{ImageFormat, ImageReader, Limits, RgbImage};
use std::io::Cursor;
use std::path::Path;
use thiserror::Error;

/// Default cap on decoded pixels (width × height): 40 MP covers phone photos.
pub const DEFAULT_MAX_PIXELS: u64 = 40_000_000;

/// Longest accepted image side. Resizing works a row or column at a time: a side of
/// 40,000,000 pixels (a 116 KB PNG of 40 MP) makes the resampler ask for tens of GB,
/// and an allocation failure aborts the process. 16384 covers panoramas and 200 MP photos.
pub const MAX_IMAGE_SIDE: u32 = 16_384;

/// Why an image could not be decoded.
#[derive(Debug, Error)]
pub enum DecodeError {
    /// No bytes at all.
    #[error("empty image")]
    Empty,
    /// Not JPEG, PNG or WebP.
    #[error("unsupported or unrecognised image format (expected JPEG, PNG or WebP)")]
    UnknownFormat,
    /// The header declares more pixels than allowed.
    #[error("image of {width}×{height} pixels exceeds the limit of {max} pixels")]
    TooLarge {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
        /// Limit in pixels.
        max: u64,
    },
    /// A side is longer than [`MAX_IMAGE_SIDE`].
    #[error(
        "image of {width}×{height} pixels has a side over the limit of {MAX_IMAGE_SIDE} pixels"
    )]
    SideTooLong {
        /// Declared width.
        width: u32,
        /// Declared height.
        height: u32,
    },
    /// The data is truncated or corrupt.
    #[error("corrupt or truncated image: {0}")]
    Corrupt(String),
}

/// The format and size an image's header declares, checked as [`decode_image`] checks
/// them (format, at most `max_pixels`, sides, a JPEG that is truncated or cannot fill its
/// size) without decoding a pixel: what a pixel budget is charged before decoding.
pub fn image_size(bytes: &[u8], max_pixels: u64) -> Result<(ImageFormat, u32, u32), DecodeError> {
    if bytes.is_empty() {
        return Err(DecodeError::Empty);
    }
    let probe = reader(bytes)?;
    let format = probe.format().ok_or(DecodeError::UnknownFormat)?;
    if !matches!(
        format,
        ImageFormat::Jpeg | ImageFormat::Png | ImageFormat::WebP
    ) {
        return Err(DecodeError::UnknownFormat);
    }
    let (width, height) = probe
        .into_dimensions()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    if width == 0 || height == 0 {
        return Err(DecodeError::Corrupt(format!(
            "image has size {width}×{height}"
        )));
    }
    if width as u64 * height as u64 > max_pixels {
        return Err(DecodeError::TooLarge {
            width,
            height,
            max: max_pixels,
        });
    }
    check_shape(width, height)?;
    if format == ImageFormat::Jpeg && !jpeg_is_complete(bytes) {
        return Err(DecodeError::Corrupt(
            "the JPEG data ends before its end-of-image marker (truncated file or upload?)".into(),
        ));
    }
    if format == ImageFormat::Jpeg {
        check_jpeg_fills(bytes, width, height)?;
    }
    Ok((format, width, height))
}

fn reader(bytes: &[u8]) -> Result<ImageReader<Cursor<&[u8]>>, DecodeError> {
    ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))
}

/// Codec working memory allowed on top of the decoded pixels.
const CODEC_SLACK: u64 = 64 << 20;

/// The size [`decode_image_for`] decodes `bytes` to for `target`, and the pixels that
/// decoding holds at once (what the pixel budgets charge): the declared size, or a JPEG's
/// reduced one. A progressive JPEG holds its full-size coefficients until the last scan,
/// so it is charged its declared size whatever the scale. Checked and read from the
/// header as [`image_size`] does.
pub fn decoded_size(
    bytes: &[u8],
    max_pixels: u64,
    target: Option<DecodeTarget>,
) -> Result<((u32, u32), u64), DecodeError> {
    let (format, width, height) = image_size(bytes, max_pixels)?;
    let declared = width as u64 * height as u64;
    if format != ImageFormat::Jpeg {
        return Ok(((width, height), declared));
    }
    let d = decode_jpeg::plan(bytes, width, height, target);
    let (w, h) = decode_jpeg::scaled_size(width, height, d);
    let progressive = decode_jpeg::jpeg_frame(bytes).is_some_and(|f| f.progressive);
    let held = if progressive {
        declared
    } else {
        w as u64 * h as u64
    };
    Ok(((w, h), held))
}

/// Decodes JPEG/PNG/WebP bytes to RGB, refusing images over `max_pixels` before decoding.
/// PNG is decoded a row at a time straight to RGB ([`super::decode_png`]): 3 bytes per
/// pixel whatever its depth; JPEG decodes to RGB directly; WebP may pass through RGBA.
pub fn decode_image(bytes: &[u8], max_pixels: u64) -> Result<RgbImage, DecodeError> {
    decode_image_for(bytes, max_pixels, None)
}

/// As [`decode_image`], but a JPEG at least twice `target` on both sides is decoded at
/// reduced scale ([`super::decode_jpeg`]): to the smallest of 1/8, 1/4, 1/2 of its size
/// that keeps both sides at or above `target`, which is what the resize after it needs.
pub fn decode_image_for(
    bytes: &[u8],
    max_pixels: u64,
    target: Option<DecodeTarget>,
) -> Result<RgbImage, DecodeError> {
    let (format, width, height) = image_size(bytes, max_pixels)?;
    if format == ImageFormat::Png {
        return super::decode_png::decode_png_rgb(bytes, width, height, CODEC_SLACK as usize);
    }
    if format == ImageFormat::Jpeg {
        let d = decode_jpeg::plan(bytes, width, height, target);
        if d > 1 {
            return decode_jpeg::decode_scaled(bytes, width, height, d);
        }
    }
    let mut r = reader(bytes)?;
    let mut limits = Limits::default();
    // RGBA8 is the widest buffer JPEG and WebP decode to, plus codec working memory.
    limits.max_alloc = Some(max_pixels.saturating_mul(4).saturating_add(CODEC_SLACK));
    r.limits(limits);
    let img = r
        .decode()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    Ok(img.into_rgb8())
}

/// Refuses a declared size whose resizing would need far more memory than its pixels: the
/// resampler's intermediate buffer is (longest side) × (network input side) floats, so
/// the side is bounded as well as the pixel count.
fn check_shape(width: u32, height: u32) -> Result<(), DecodeError> {
    if width.max(height) > MAX_IMAGE_SIDE {
        return Err(DecodeError::SideTooLong { width, height });
    }
    Ok(())
}

/// Refuses a Huffman-coded JPEG whose data is too short for its declared size: every 8×8
/// block of the full-resolution component costs at least one bit (a Huffman code is never
/// shorter), so a 9.7 KB file cannot hold 6000 × 6666 pixels; the decoder would fill the
/// missing blocks with grey and the client get candidates for a grey picture.
/// Arithmetic-coded JPEGs (which can do better) are left to the decoder.
fn check_jpeg_fills(b: &[u8], width: u32, height: u32) -> Result<(), DecodeError> {
    if !decode_jpeg::jpeg_frame(b).is_some_and(|f| f.huffman) {
        return Ok(());
    }
    let blocks = (width as u64).div_ceil(8) * (height as u64).div_ceil(8);
    let needed = blocks.div_ceil(8);
    if (b.len() as u64) < needed {
        return Err(DecodeError::Corrupt(format!(
            "the JPEG declares {width}×{height} pixels but its {} bytes cannot hold them \
             (at least {needed} bytes needed): the header lies about the size",
            b.len()
        )));
    }
    Ok(())
}

/// False for JPEG data that ends before its end-of-image marker. The JPEG decoder fills a
/// truncated scan with grey instead of failing, and a client whose upload was cut must
/// hear so rather than get candidates for half an image. Walks the marker segments (an
/// EXIF thumbnail's own end marker sits inside a skipped segment), then each scan's
/// entropy-coded data up to the next marker. Anything that is not JPEG passes.
fn jpeg_is_complete(b: &[u8]) -> bool {
    if !b.starts_with(&[0xFF, 0xD8]) {
        return true;
    }
    let mut i = 2;
    loop {
        // Like libjpeg, skip stray bytes and fill bytes up to the marker code.
        while i < b.len() && b[i] != 0xFF {
            i += 1;
        }
        while i < b.len() && b[i] == 0xFF {
            i += 1;
        }
        let Some(&marker) = b.get(i) else {
            return false;
        };
        i += 1;
        match marker {
            0xD9 => return true,
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        let Some(len) = b
            .get(i..i + 2)
            .map(|l| u16::from_be_bytes([l[0], l[1]]) as usize)
        else {
            return false;
        };
        i += len;
        if marker == 0xDA {
            // Entropy-coded data: 0xFF is followed by a stuffed 0x00 or a restart marker,
            // anything else is the next marker.
            loop {
                match b.get(i..i + 2) {
                    None => return false,
                    Some([0xFF, n]) if *n == 0x00 || (0xD0..=0xD7).contains(n) => i += 2,
                    Some([0xFF, _]) => break,
                    // Straight to the next 0xFF: this loop walks the whole scan (2.7 MB
                    // for a phone photo), twice per request (budget, then decode).
                    Some(_) => match memchr::memchr(0xFF, &b[i + 1..]) {
                        Some(p) => i += 1 + p,
                        None => return false,
                    },
                }
            }
        }
    }
}

/// Reads and decodes an image file; errors name the file.
pub fn open_image(path: &Path, max_pixels: u64) -> anyhow::Result<RgbImage> {
    open_image_for(path, max_pixels, None)
}

/// Reads and decodes an image file as [`decode_image_for`] does; errors name the file.
pub fn open_image_for(
    path: &Path,
    max_pixels: u64,
    target: Option<DecodeTarget>,
) -> anyhow::Result<RgbImage> {
    let bytes =
        std::fs::read(path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
    decode_image_for(&bytes, max_pixels, target)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png(w: u32, h: u32) -> Vec<u8> {
        let mut out = Vec::new();
        RgbImage::new(w, h)
            .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    #[test]
    fn decodes_and_refuses_bad_input() {
        assert_eq!(decode_image(&png(4, 3), 100).unwrap().dimensions(), (4, 3));
        assert!(matches!(decode_image(&[], 100), Err(DecodeError::Empty)));
        assert!(matches!(
            decode_image(b"hello world, not an image", 100),
            Err(DecodeError::UnknownFormat)
        ));
        assert!(matches!(
            decode_image(&png(20, 10), 100),
            Err(DecodeError::TooLarge {
                width: 20,
                height: 10,
                ..
            })
        ));
        let mut truncated = png(64, 64);
        truncated.truncate(truncated.len() / 2);
        assert!(matches!(
            decode_image(&truncated, 1 << 20),
            Err(DecodeError::Corrupt(_))
        ));
    }

    fn crc32(data: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in data {
            c ^= b as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }

    #[test]
    fn long_sided_images_are_refused_from_the_header() {
        assert!(matches!(
            decode_image(&png(1, MAX_IMAGE_SIDE + 1), DEFAULT_MAX_PIXELS),
            Err(DecodeError::SideTooLong { .. })
        ));
        let (w, h) = (MAX_IMAGE_SIDE, 1);
        assert_eq!(
            decode_image(&png(w, h), 1 << 20).unwrap().dimensions(),
            (w, h)
        );
    }

    #[test]
    fn header_claiming_huge_size_is_refused_before_decoding() {
        // A PNG whose IHDR says 100000×100000: refused from the header alone.
        let mut bytes = png(1, 1);
        bytes[16..20].copy_from_slice(&100_000u32.to_be_bytes());
        bytes[20..24].copy_from_slice(&100_000u32.to_be_bytes());
        // Keep the chunk CRC valid so that only the size is wrong.
        let crc = crc32(&bytes[12..29]);
        bytes[29..33].copy_from_slice(&crc.to_be_bytes());
        match decode_image(&bytes, DEFAULT_MAX_PIXELS) {
            Err(DecodeError::TooLarge {
                width: 100_000,
                height: 100_000,
                ..
            }) => {}
            other => panic!("unexpected {other:?}"),
        }
    }

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img =
            image::RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 90]));
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .encode_image(&img)
            .unwrap();
        out
    }

    #[test]
    fn a_jpeg_whose_header_lies_about_its_size_is_refused() {
        let mut lying = jpeg(64, 48);
        assert!(decode_jpeg::jpeg_frame(&lying).unwrap().huffman);
        // Patch the SOF0 frame header (FFC0, length, precision, height, width).
        let sof = lying.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
        lying[sof + 5..sof + 7].copy_from_slice(&6666u16.to_be_bytes());
        lying[sof + 7..sof + 9].copy_from_slice(&6000u16.to_be_bytes());
        match decode_image(&lying, DEFAULT_MAX_PIXELS) {
            Err(DecodeError::Corrupt(m)) => assert!(m.contains("lies"), "{m}"),
            other => panic!("unexpected {other:?}"),
        }
        // A real image of few bytes per block (flat grey, 2048 × 2048) still decodes.
        let grey = image::RgbImage::from_pixel(2048, 2048, image::Rgb([128, 128, 128]));
        let mut flat = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut flat, 50)
            .encode_image(&grey)
            .unwrap();
        assert!(
            decode_image(&flat, DEFAULT_MAX_PIXELS).is_ok(),
            "{} bytes",
            flat.len()
        );
    }

    #[test]
    fn truncated_jpegs_are_caught() {
        let full = jpeg(64, 48);
        assert!(jpeg_is_complete(&full));
        // Bytes after the end marker are tolerated, as decoders do.
        assert!(jpeg_is_complete(&[full.as_slice(), b"trailer"].concat()));
        for cut in [3, 20, full.len() / 2, full.len() - 1] {
            assert!(!jpeg_is_complete(&full[..cut]), "cut at {cut}");
        }
        assert!(jpeg_is_complete(b"\x89PNG anything"));
        assert!(jpeg_is_complete(b""));
    }
}
