//! Image decoding with limits: the pixel count is checked from the header before any pixel
//! is decoded, so a decompression bomb costs nothing.

use super::decode_jpeg::{self, DecodeTarget};
use image::{ImageFormat, ImageReader, Limits, RgbImage};
use std::io::Cursor;
use std::path::Path;
use thiserror::Error;

/// Default cap on decoded pixels (width × height): 40 MP covers phone photos.
pub const DEFAULT_MAX_PIXELS: u64 = 40_000_000;

/// Default cap on the scans of one JPEG. Every scan of a progressive JPEG walks every block
/// of the image again, so a file of a few hundred KB with thousands of near-empty scans
/// costs minutes of a core (a scan bomb). Encoders write 1 scan (baseline), 3–4
/// (non-interleaved) or about 10 (libjpeg's and Pillow's progression, mozjpeg's optimised
/// ones); libjpeg-turbo's tools suggest a bound in the hundreds. 100 is ten times what
/// real files hold; at the pixel limit it costs about what a photo of that size costs.
pub const DEFAULT_MAX_SCANS: u32 = 100;

/// A progressive JPEG with more scans than this is decoded in the heavy lane (at most
/// all cores but one, see `server::http::backpressure`): more than encoders write.
pub const TYPICAL_MAX_SCANS: u32 = 16;

/// What decoding one image may cost: its pixels and, for a JPEG, its scans.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeLimits {
    /// Most pixels (width × height) the header may declare.
    pub max_pixels: u64,
    /// Most scans a JPEG may have (`limits.max_jpeg_scans` in the server).
    pub max_scans: u32,
}

impl DecodeLimits {
    /// `max_pixels` with the default scan limit.
    pub const fn pixels(max_pixels: u64) -> Self {
        DecodeLimits {
            max_pixels,
            max_scans: DEFAULT_MAX_SCANS,
        }
    }
}

impl Default for DecodeLimits {
    fn default() -> Self {
        Self::pixels(DEFAULT_MAX_PIXELS)
    }
}

/// A bare pixel count is that many pixels with the default scan limit.
impl From<u64> for DecodeLimits {
    fn from(max_pixels: u64) -> Self {
        Self::pixels(max_pixels)
    }
}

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
    /// A JPEG with more scans than allowed (a progressive scan bomb).
    #[error(
        "the JPEG has {scans} scans, over the limit of {max} (camera and phone JPEGs have \
         at most about 10; each scan decodes the whole image again)"
    )]
    TooManyScans {
        /// Scans counted (in the file, or the one being read when the decoder stopped).
        scans: u32,
        /// The limit.
        max: u32,
    },
    /// The data is truncated or corrupt.
    #[error("corrupt or truncated image: {0}")]
    Corrupt(String),
    /// The work was cancelled (its request timed out or went away) before it finished.
    #[error("decoding was stopped: the request was cancelled")]
    Cancelled,
}

/// The format and size an image's header declares, checked as [`decode_image`] checks
/// them (format, at most `max_pixels`, sides, a JPEG that is truncated, cannot fill its
/// size or has more than `max_scans` scans) without decoding a pixel: what a pixel budget
/// is charged before decoding.
pub fn image_size(
    bytes: &[u8],
    limits: impl Into<DecodeLimits>,
) -> Result<(ImageFormat, u32, u32), DecodeError> {
    Ok(checked(bytes, limits.into())?.header)
}

/// What [`checked`] read: the header and, for a JPEG, its scans.
struct Checked {
    header: (ImageFormat, u32, u32),
    scans: u32,
}

fn checked(bytes: &[u8], limits: DecodeLimits) -> Result<Checked, DecodeError> {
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
    if width as u64 * height as u64 > limits.max_pixels {
        return Err(DecodeError::TooLarge {
            width,
            height,
            max: limits.max_pixels,
        });
    }
    check_shape(width, height)?;
    let mut scans = 0;
    if format == ImageFormat::Jpeg {
        let walk = decode_jpeg::jpeg_walk(bytes);
        if !walk.complete {
            return Err(DecodeError::Corrupt(
                "the JPEG data ends before its end-of-image marker (truncated file or upload?)"
                    .into(),
            ));
        }
        // Counted in the walk, before any scan is decoded: a scan bomb costs a memchr pass.
        if walk.scans > limits.max_scans {
            return Err(DecodeError::TooManyScans {
                scans: walk.scans,
                max: limits.max_scans,
            });
        }
        scans = walk.scans;
        decode_jpeg::check_jpeg_fills(bytes, width, height)?;
    }
    Ok(Checked {
        header: (format, width, height),
        scans,
    })
}

fn reader(bytes: &[u8]) -> Result<ImageReader<Cursor<&[u8]>>, DecodeError> {
    ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))
}

/// Codec working memory allowed on top of the decoded pixels.
const CODEC_SLACK: u64 = 64 << 20;

/// How [`decode_image_for`] will decode an image, read from its header
/// ([`decoded_size`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodePlan {
    /// The decoded size: the declared one, or a JPEG's reduced one.
    pub size: (u32, u32),
    /// The pixels decoding holds at once (what the pixel budgets charge). A progressive
    /// JPEG holds its full-size coefficients until the last scan, so it is charged its
    /// declared size whatever the scale.
    pub held: u64,
    /// A progressive JPEG with more scans than encoders write ([`TYPICAL_MAX_SCANS`]):
    /// up to the scan limit, each scan decodes the whole image again.
    pub heavy: bool,
}

/// The [`DecodePlan`] of `bytes` for `target`, checked and read from the header as
/// [`image_size`] does.
pub fn decoded_size(
    bytes: &[u8],
    limits: impl Into<DecodeLimits>,
    target: Option<DecodeTarget>,
) -> Result<DecodePlan, DecodeError> {
    let Checked {
        header: (format, width, height),
        scans,
    } = checked(bytes, limits.into())?;
    let declared = width as u64 * height as u64;
    if format != ImageFormat::Jpeg {
        return Ok(DecodePlan {
            size: (width, height),
            held: declared,
            heavy: false,
        });
    }
    let d = decode_jpeg::plan(bytes, width, height, target);
    let (w, h) = decode_jpeg::scaled_size(width, height, d);
    let progressive = decode_jpeg::jpeg_frame(bytes).is_some_and(|f| f.progressive);
    Ok(DecodePlan {
        size: (w, h),
        held: if progressive {
            declared
        } else {
            w as u64 * h as u64
        },
        heavy: progressive && scans > TYPICAL_MAX_SCANS,
    })
}

/// Decodes JPEG/PNG/WebP bytes to RGB, refusing images over `max_pixels` before decoding.
/// PNG is decoded a row at a time straight to RGB ([`super::decode_png`]): 3 bytes per
/// pixel whatever its depth; JPEG decodes to RGB directly; WebP may pass through RGBA.
pub fn decode_image(
    bytes: &[u8],
    limits: impl Into<DecodeLimits>,
) -> Result<RgbImage, DecodeError> {
    decode_image_for(bytes, limits, None)
}

/// As [`decode_image`], but a JPEG at least twice `target` on both sides is decoded at
/// reduced scale ([`super::decode_jpeg`]): to the smallest of 1/8, 1/4, 1/2 of its size
/// that keeps both sides at or above `target`, which is what the resize after it needs.
/// Inside a [`super::cancel::scope`], a cancelled request stops the decode
/// ([`DecodeError::Cancelled`]).
pub fn decode_image_for(
    bytes: &[u8],
    limits: impl Into<DecodeLimits>,
    target: Option<DecodeTarget>,
) -> Result<RgbImage, DecodeError> {
    let limits = limits.into();
    super::cancel::check()?;
    let (format, width, height) = image_size(bytes, limits)?;
    if format == ImageFormat::Png {
        return super::decode_png::decode_png_rgb(bytes, width, height, CODEC_SLACK as usize);
    }
    if format == ImageFormat::Jpeg {
        let d = decode_jpeg::plan(bytes, width, height, target);
        if d > 1 {
            return decode_jpeg::decode_scaled(bytes, width, height, d, limits.max_scans);
        }
    }
    let mut r = reader(bytes)?;
    let mut limits_img = Limits::default();
    // RGBA8 is the widest buffer JPEG and WebP decode to, plus codec working memory.
    limits_img.max_alloc = Some(
        limits
            .max_pixels
            .saturating_mul(4)
            .saturating_add(CODEC_SLACK),
    );
    r.limits(limits_img);
    let img = r
        .decode()
        .map_err(|e| DecodeError::Corrupt(e.to_string()))?;
    super::cancel::check()?;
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

/// Reads and decodes an image file; errors name the file.
pub fn open_image(path: &Path, limits: impl Into<DecodeLimits>) -> anyhow::Result<RgbImage> {
    open_image_for(path, limits, None)
}

/// Reads and decodes an image file as [`decode_image_for`] does; errors name the file.
pub fn open_image_for(
    path: &Path,
    limits: impl Into<DecodeLimits>,
    target: Option<DecodeTarget>,
) -> anyhow::Result<RgbImage> {
    let bytes =
        std::fs::read(path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
    decode_image_for(&bytes, limits, target).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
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
}
