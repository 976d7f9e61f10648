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

/// Decodes a JPEG at 1/`d` of its `width × height` (d = 2, 4 or 8) to RGB, through libjpeg
/// ([`super::libjpeg`]): at most `max_scans` scans, stopped when the request is cancelled;
/// libjpeg's fatal errors become [`DecodeError::Corrupt`].
pub(crate) fn decode_scaled(
    bytes: &[u8],
    width: u32,
    height: u32,
    d: u32,
    max_scans: u32,
) -> Result<RgbImage, DecodeError> {
    let ((w, h), rgb) = super::libjpeg::decode(bytes, (width, height), d, max_scans)?;
    RgbImage::from_raw(w, h, rgb).ok_or_else(|| DecodeError::Corrupt("JPEG buffer size".into()))
}

/// Refuses a Huffman-coded JPEG whose data is too short for its declared size: every 8×8
/// block of the full-resolution component costs at least one bit (a Huffman code is never
/// shorter), so a 9.7 KB file cannot hold 6000 × 6666 pixels; the decoder would fill the
/// missing blocks with grey and the client get candidates for a grey picture.
/// Arithmetic-coded JPEGs (which can do better) are left to the decoder.
pub(crate) fn check_jpeg_fills(b: &[u8], width: u32, height: u32) -> Result<(), DecodeError> {
    if !jpeg_frame(b).is_some_and(|f| f.huffman) {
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

/// What [`jpeg_walk`] saw of a JPEG's segments.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct JpegWalk {
    /// False for JPEG data that ends before its end-of-image marker. The JPEG decoder
    /// fills a truncated scan with grey instead of failing, and a client whose upload was
    /// cut must hear so rather than get candidates for half an image.
    pub complete: bool,
    /// Start-of-scan markers up to the end (or the cut).
    pub scans: u32,
}

/// Walks the marker segments of a JPEG (an EXIF thumbnail's own end marker sits inside a
/// skipped segment), then each scan's entropy-coded data up to the next marker, counting
/// the scans. Anything that is not JPEG is complete with no scans.
pub(crate) fn jpeg_walk(b: &[u8]) -> JpegWalk {
    let mut walk = JpegWalk {
        complete: false,
        scans: 0,
    };
    if !b.starts_with(&[0xFF, 0xD8]) {
        walk.complete = true;
        return walk;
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
            return walk;
        };
        i += 1;
        match marker {
            0xD9 => {
                walk.complete = true;
                return walk;
            }
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        let Some(len) = b
            .get(i..i + 2)
            .map(|l| u16::from_be_bytes([l[0], l[1]]) as usize)
        else {
            return walk;
        };
        i += len;
        if marker == 0xDA {
            walk.scans += 1;
            // Entropy-coded data: 0xFF is followed by a stuffed 0x00 or a restart marker,
            // anything else is the next marker.
            loop {
                match b.get(i..i + 2) {
                    None => return walk,
                    Some([0xFF, n]) if *n == 0x00 || (0xD0..=0xD7).contains(n) => i += 2,
                    Some([0xFF, _]) => break,
                    // Straight to the next 0xFF: this loop walks the whole scan (2.7 MB
                    // for a phone photo), twice per request (budget, then decode).
                    Some(_) => match memchr::memchr(0xFF, &b[i + 1..]) {
                        Some(p) => i += 1 + p,
                        None => return walk,
                    },
                }
            }
        }
    }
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
        let img = decode_scaled(&b, 64, 48, 4, 100).unwrap();
        assert_eq!(img.dimensions(), (16, 12));
        // The block averages of a smooth ramp: close to the full image's pixels there.
        assert!(img.get_pixel(8, 0).0[0].abs_diff((8 * 4 * 7 + 14) as u8) < 12);
        // A header that disagrees with the caller's size, and no image at all: errors.
        assert!(decode_scaled(&b, 65, 48, 2, 100).is_err());
        assert!(decode_scaled(b"\xFF\xD8 not a jpeg", 64, 48, 2, 100).is_err());
        // Entropy-coded data cut and followed by garbage: libjpeg's own error or its
        // grey fill (the truncation check runs before, in `image_size`), never a panic.
        let mut bad = b[..b.len() / 2].to_vec();
        bad.extend([0xFF, 0x00, 0x17, 0xFF, 0xC4, 0x00, 0x02, 0xFF, 0xD9]);
        if let Ok(img) = decode_scaled(&bad, 64, 48, 2, 100) {
            assert_eq!(img.dimensions(), (32, 24));
        }
    }

    #[test]
    fn truncated_jpegs_are_caught() {
        let full = jpeg(64, 48);
        assert_eq!(
            jpeg_walk(&full),
            JpegWalk {
                complete: true,
                scans: 1
            }
        );
        // Bytes after the end marker are tolerated, as decoders do.
        assert!(jpeg_walk(&[full.as_slice(), b"trailer"].concat()).complete);
        for cut in [3, 20, full.len() / 2, full.len() - 1] {
            assert!(!jpeg_walk(&full[..cut]).complete, "cut at {cut}");
        }
        assert!(jpeg_walk(b"\x89PNG anything").complete);
        assert!(jpeg_walk(b"").complete);
    }
}
