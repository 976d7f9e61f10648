//! Progressive JPEGs written by libjpeg (mozjpeg's, with libjpeg's own progression), and
//! scan bombs made from them as an attacker makes them: the last scan repeated thousands
//! of times. libjpeg decodes a repeated scan (it warns of a bogus progression and goes
//! on), walking every block of the image again each time; a near-empty scan of a flat
//! image is a few dozen bytes.

#![allow(dead_code)]

use mozjpeg::{ColorSpace, Compress};

/// A progressive JPEG of `w × h` RGB pixels from `pixel`, with libjpeg's standard
/// progression (about 10 scans for colour), as `cjpeg -progressive` writes it.
pub fn progressive_jpeg(w: usize, h: usize, pixel: impl Fn(usize, usize) -> [u8; 3]) -> Vec<u8> {
    libjpeg_encode(w, h, pixel, true)
}

/// `pixel` encoded by libjpeg-turbo's defaults (no mozjpeg trellis, so that the baseline
/// and progressive files of a picture hold the same coefficients and decode the same),
/// progressive or baseline.
pub fn libjpeg_encode(
    w: usize,
    h: usize,
    pixel: impl Fn(usize, usize) -> [u8; 3],
    progressive: bool,
) -> Vec<u8> {
    let mut c = Compress::new(ColorSpace::JCS_RGB);
    c.set_fastest_defaults();
    c.set_size(w, h);
    c.set_quality(85.0);
    // libjpeg's fixed script, not mozjpeg's search (what most encoders write); set before
    // the progression, which it would clear.
    c.set_optimize_scans(false);
    if progressive {
        c.set_progressive_mode();
    }
    let mut c = c.start_compress(Vec::new()).unwrap();
    let mut rgb = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            rgb.extend(pixel(x, y));
        }
    }
    c.write_scanlines(&rgb).unwrap();
    c.finish().unwrap()
}

/// The byte ranges of the scans of `jpeg`: each from its tables (DHT segments right
/// before the SOS) to the end of its entropy-coded data.
fn scans(jpeg: &[u8]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let (mut i, mut tables) = (2, None);
    while i + 4 <= jpeg.len() {
        assert_eq!(jpeg[i], 0xFF, "marker expected at {i}");
        let m = jpeg[i + 1];
        if m == 0xD9 {
            break;
        }
        let len = u16::from_be_bytes([jpeg[i + 2], jpeg[i + 3]]) as usize;
        let start = i;
        i += 2 + len;
        match m {
            0xC4 => {
                tables.get_or_insert(start);
            }
            0xDA => {
                // Entropy-coded data to the next marker that is not a stuffed byte or RST.
                while !(jpeg[i] == 0xFF
                    && jpeg[i + 1] != 0
                    && !(0xD0..=0xD7).contains(&jpeg[i + 1]))
                {
                    i += 1;
                }
                out.push((tables.take().unwrap_or(start), i));
            }
            _ => tables = None,
        }
    }
    out
}

/// The number of scans of `jpeg`.
pub fn scan_count(jpeg: &[u8]) -> usize {
    scans(jpeg).len()
}

/// `jpeg` with its last scan repeated until it has `total` scans.
pub fn with_scans(jpeg: &[u8], total: usize) -> Vec<u8> {
    let s = scans(jpeg);
    assert!(total >= s.len(), "{total} < the {} scans it has", s.len());
    let (a, b) = *s.last().unwrap();
    let mut out = jpeg[..b].to_vec();
    for _ in s.len()..total {
        out.extend_from_slice(&jpeg[a..b]);
    }
    out.extend_from_slice(&jpeg[b..]);
    out
}

/// A scan bomb: a flat grey `w × h` progressive JPEG with `total` scans.
pub fn scan_bomb(w: usize, h: usize, total: usize) -> Vec<u8> {
    with_scans(&progressive_jpeg(w, h, |_, _| [128, 128, 128]), total)
}
