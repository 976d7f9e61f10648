//! JPEG decoding at reduced scale: a phone photo far larger than the network input is
//! decoded at 1/2, 1/4 or 1/8 of its size by libjpeg's scaled IDCT (mozjpeg's libjpeg-turbo),
//! which skips most of the inverse transform, the colour conversion and the resizing of
//! pixels that would be thrown away. The scale is the smallest that keeps both sides at or
//! above what the resize after it needs ([`DecodeTarget`]), so what follows is still a
//! downscale, as on a fully decoded image.

use super::decode::DecodeError;
use image::RgbImage;

/// The smallest decoded size the resize after decoding needs: the network input for
/// `hard_resize` and `central_crop`, the input's shorter side on both sides for the
/// methods that resize the shorter side (see `TestMethod::decode_target`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeTarget {
    /// Minimum decoded width in pixels.
    pub width: u32,
    /// Minimum decoded height in pixels.
    pub height: u32,
}

/// The JPEG scale denominators libjpeg offers below full size, largest first.
const DENOMINATORS: [u32; 3] = [8, 4, 2];

/// The largest denominator `d` among 8, 4 and 2 at which a `width × height` JPEG still
/// decodes to at least `target` on both sides (libjpeg's scaled size is `⌈side / d⌉`), or 1.
pub fn jpeg_scale(width: u32, height: u32, target: DecodeTarget) -> u32 {
    DENOMINATORS
        .into_iter()
        .find(|&d| width.div_ceil(d) >= target.width && height.div_ceil(d) >= target.height)
        .unwrap_or(1)
}

/// The size a `width × height` JPEG decodes to at denominator `d`.
pub fn scaled_size(width: u32, height: u32, d: u32) -> (u32, u32) {
    (width.div_ceil(d), height.div_ceil(d))
}

/// What the first frame header of a JPEG says: its coding process, bits per sample and
/// number of components.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Frame {
    /// Huffman-coded (SOF0..SOF3, SOF5..SOF7) rather than arithmetic-coded.
    pub huffman: bool,
    /// Baseline, extended or progressive Huffman (SOF0, SOF1, SOF2): what libjpeg scales;
    /// not lossless, hierarchical nor arithmetic-coded.
    pub scalable: bool,
    /// Progressive (SOF2, SOF6, SOF10, SOF14): decoders keep every coefficient of the full
    /// image until the last scan, whatever the output scale.
    pub progressive: bool,
    /// Bits per sample (8 for nearly every JPEG; 12 exists).
    pub precision: u8,
    /// 1 (grey), 3 (YCbCr or RGB) or 4 (CMYK, YCCK).
    pub components: u8,
}

/// Reads the first frame header of `b`, walking its marker segments.
pub(crate) fn jpeg_frame(b: &[u8]) -> Option<Frame> {
    let mut i = 2;
    while let (Some(&0xFF), Some(&m)) = (b.get(i), b.get(i + 1)) {
        let huffman = matches!(m, 0xC0..=0xC3 | 0xC5..=0xC7);
        if huffman || matches!(m, 0xC9..=0xCB | 0xCD..=0xCF) {
            let (&precision, &components) = (b.get(i + 4)?, b.get(i + 9)?);
            return Some(Frame {
                huffman,
                scalable: matches!(m, 0xC0..=0xC2),
                progressive: matches!(m, 0xC2 | 0xC6 | 0xCA | 0xCE),
                precision,
                components,
            });
        }
        if m == 0xDA {
            return None;
        }
        let len = b
            .get(i + 2..i + 4)
            .map(|l| u16::from_be_bytes([l[0], l[1]]))?;
        i += 2 + len as usize;
    }
    None
}

/// The denominator to decode `bytes` (a JPEG of `width × height`, already checked by
/// `image_size`) at for `target`: 1 (a full decode by the `image` crate) unless the file
/// is an 8-bit baseline, extended or progressive grey or colour JPEG at least twice the
/// target (CMYK, 12-bit, lossless and arithmetic-coded files take the full decoder).
pub(crate) fn plan(bytes: &[u8], width: u32, height: u32, target: Option<DecodeTarget>) -> u32 {
    let Some(target) = target else { return 1 };
    match jpeg_frame(bytes) {
        Some(f) if f.scalable && f.precision == 8 && matches!(f.components, 1 | 3) => {
            jpeg_scale(width, height, target)
        }
        _ => 1,
    }
}

/// Decodes a JPEG at 1/`d` of its `width × height` (d = 2, 4 or 8) to RGB. libjpeg's
/// fatal errors unwind out of the C code (mozjpeg's error manager) and come back here as
/// [`DecodeError::Corrupt`].
pub(crate) fn decode_scaled(
    bytes: &[u8],
    width: u32,
    height: u32,
    d: u32,
) -> Result<RgbImage, DecodeError> {
    let (w, h) = scaled_size(width, height, d);
    let run = || -> std::io::Result<Vec<u8>> {
        let mut dec = mozjpeg::Decompress::new_mem(bytes)?;
        if dec.size() != (width as usize, height as usize) {
            return Err(std::io::Error::other(
                "the JPEG header changed between reads",
            ));
        }
        dec.scale((8 / d) as u8);
        let mut started = dec.rgb()?;
        if (started.width(), started.height()) != (w as usize, h as usize) {
            return Err(std::io::Error::other("unexpected scaled JPEG size"));
        }
        let mut rgb = vec![0u8; w as usize * h as usize * 3];
        let rows = started.read_scanlines_into(&mut rgb)?.len();
        if rows != rgb.len() {
            return Err(std::io::Error::other(
                "the JPEG has fewer rows than its height",
            ));
        }
        started.finish()?;
        Ok(rgb)
    };
    let rgb = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(Ok(rgb)) => rgb,
        Ok(Err(e)) => return Err(DecodeError::Corrupt(e.to_string())),
        Err(payload) => {
            let msg = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "the JPEG decoder failed".into());
            return Err(DecodeError::Corrupt(msg));
        }
    };
    RgbImage::from_raw(w, h, rgb).ok_or_else(|| DecodeError::Corrupt("JPEG buffer size".into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(width: u32, height: u32) -> DecodeTarget {
        DecodeTarget { width, height }
    }

    #[test]
    fn the_scale_is_the_largest_that_keeps_both_sides_at_or_above_the_target() {
        // A 12 MP photo to 320 × 240: 504 × 378 at 1/8.
        assert_eq!(jpeg_scale(4032, 3024, t(320, 240)), 8);
        assert_eq!(scaled_size(4032, 3024, 8), (504, 378));
        // To 640 × 480: 1/4 (1008 × 756); 1/8 would be 504 wide, under 640.
        assert_eq!(jpeg_scale(4032, 3024, t(640, 480)), 4);
        // The side that binds is the one closer to its target: a portrait photo into a
        // landscape input needs the width.
        assert_eq!(jpeg_scale(3024, 4032, t(640, 480)), 4);
        assert_eq!(jpeg_scale(3024, 4032, t(1600, 480)), 1);
        // Exactly twice the target: 1/2 gives the target itself.
        assert_eq!(jpeg_scale(640, 480, t(320, 240)), 2);
        // libjpeg rounds up: 2553 / 8 → ⌈319.1⌉ = 320 fits at 1/8, 2552 / 8 = 319 does not;
        // likewise 639 / 2 → 320 fits at 1/2, 638 / 2 = 319 does not.
        assert_eq!(jpeg_scale(2553, 2000, t(320, 240)), 8);
        assert_eq!(jpeg_scale(2552, 2000, t(320, 240)), 4);
        assert_eq!(jpeg_scale(639, 480, t(320, 240)), 2);
        // Under twice the target, or smaller than it: no reduction.
        assert_eq!(jpeg_scale(638, 480, t(320, 240)), 1);
        assert_eq!(jpeg_scale(100, 80, t(320, 240)), 1);
    }

    fn jpeg(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_fn(w, h, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, 90]));
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .encode_image(&img)
            .unwrap();
        out
    }

    #[test]
    fn frames_are_read_and_only_plain_jpegs_are_scaled() {
        let b = jpeg(64, 48);
        let f = jpeg_frame(&b).unwrap();
        assert_eq!((f.huffman, f.scalable, f.progressive), (true, true, false));
        assert_eq!((f.precision, f.components), (8, 3));
        assert_eq!(plan(&b, 64, 48, Some(t(8, 6))), 8);
        assert_eq!(plan(&b, 64, 48, None), 1);
        // An arithmetic-coded frame (SOF9) goes to the full decoder.
        let mut arith = b.clone();
        let sof = arith.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
        arith[sof + 1] = 0xC9;
        assert!(!jpeg_frame(&arith).unwrap().huffman);
        assert_eq!(plan(&arith, 64, 48, Some(t(8, 6))), 1);
        // Progressive is scaled (and flagged); lossless (SOF3) is not.
        let mut prog = b.clone();
        prog[sof + 1] = 0xC2;
        let f = jpeg_frame(&prog).unwrap();
        assert!(f.scalable && f.progressive);
        prog[sof + 1] = 0xC3;
        assert_eq!(plan(&prog, 64, 48, Some(t(8, 6))), 1);
        assert_eq!(jpeg_frame(b"\xFF\xD8\xFF"), None);
    }

    #[test]
    fn scaled_decoding_gives_the_scaled_size_and_corrupt_data_an_error() {
        let b = jpeg(64, 48);
        let img = decode_scaled(&b, 64, 48, 4).unwrap();
        assert_eq!(img.dimensions(), (16, 12));
        // The block averages of a smooth ramp: close to the full image's pixels there.
        assert!(img.get_pixel(8, 0).0[0].abs_diff((8 * 4 * 7 + 14) as u8) < 12);
        // A header that disagrees with the caller's size, and no image at all: errors.
        assert!(decode_scaled(&b, 65, 48, 2).is_err());
        assert!(decode_scaled(b"\xFF\xD8 not a jpeg", 64, 48, 2).is_err());
        // Entropy-coded data cut and followed by garbage: libjpeg's own error or its
        // grey fill (the truncation check runs before, in `image_size`), never a panic.
        let mut bad = b[..b.len() / 2].to_vec();
        bad.extend([0xFF, 0x00, 0x17, 0xFF, 0xC4, 0x00, 0x02, 0xFF, 0xD9]);
        if let Ok(img) = decode_scaled(&bad, 64, 48, 2) {
            assert_eq!(img.dimensions(), (32, 24));
        }
    }
}
