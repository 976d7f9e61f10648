//! Image geometry of the test-time methods (thesis §4.7, DVGB's `test.py`), applied to the
//! decoded query before preprocessing: aspect-preserving resize, central crop, five crops.
//! Sizes follow torchvision's conventions so that results compare with the Python anchors.

use super::decode_jpeg::DecodeTarget;
use super::test_time::TestMethod;
use crate::model::resize::resize_rgb;
use image::imageops;
use image::RgbImage;

/// Size `(height, width)` of an `h × w` image resized so that its shorter side is `side`,
/// keeping the aspect ratio (torchvision `resize(img, side)`: the longer side is truncated).
pub fn shorter_side_size(h: usize, w: usize, side: usize) -> (usize, usize) {
    let (h, w) = (h.max(1), w.max(1));
    if h <= w {
        (side, (side * w / h).max(1))
    } else {
        ((side * h / w).max(1), side)
    }
}

/// The smallest decoded size that `method`'s resize to a `height × width` network input
/// needs: the input itself for `hard_resize` and `central_crop` (both scale each side to
/// at least the input's), the input's shorter side on both sides for the methods that
/// resize the shorter side to it. A JPEG larger than this by 2, 4 or 8 is decoded at that
/// reduced scale ([`super::decode_jpeg`]).
pub fn decode_target(method: TestMethod, height: usize, width: usize) -> DecodeTarget {
    let side = |n: usize| n.min(u32::MAX as usize) as u32;
    match method {
        TestMethod::HardResize | TestMethod::CentralCrop => DecodeTarget {
            width: side(width),
            height: side(height),
        },
        TestMethod::SingleQuery
        | TestMethod::FiveCrops
        | TestMethod::NearestCrop
        | TestMethod::MajorityVoting => {
            let s = side(height.min(width));
            DecodeTarget {
                width: s,
                height: s,
            }
        }
    }
}

/// Resizes `img` (bilinear with antialiasing, the SIMD resizer preprocessing uses) to
/// `height × width`, returning a copy when it is already at that size.
pub fn resize_to(img: &RgbImage, height: usize, width: usize) -> RgbImage {
    resize_rgb(img, width as u32, height as u32)
}

/// Resizes `img` so that its shorter side is `side`, keeping the aspect ratio.
pub fn resize_shorter(img: &RgbImage, side: usize) -> RgbImage {
    let (h, w) = shorter_side_size(img.height() as usize, img.width() as usize, side);
    resize_to(img, h, w)
}

/// Offset of a centred crop of `crop` pixels in `full` pixels, rounded half to even as
/// Python's `round` in torchvision's `center_crop`.
fn centre_offset(full: usize, crop: usize) -> u32 {
    ((full.saturating_sub(crop)) as f64 / 2.0).round_ties_even() as u32
}

/// The `height × width` crop at (`x`, `y`).
fn crop(img: &RgbImage, x: u32, y: u32, height: usize, width: usize) -> RgbImage {
    imageops::crop_imm(img, x, y, width as u32, height as u32).to_image()
}

/// The largest central crop with the aspect ratio of `height × width`, at that size: the
/// image is scaled so that it covers the target, then cropped in the middle.
pub fn central_crop(img: &RgbImage, height: usize, width: usize) -> RgbImage {
    let (ih, iw) = (img.height().max(1) as f64, img.width().max(1) as f64);
    let scale = (height as f64 / ih).max(width as f64 / iw);
    // Rounding (not flooring) the scaled size, then never below the target, avoids the
    // one-pixel shortfall that DVGB guards against with an assert.
    let sh = ((ih * scale).round() as usize).max(height);
    let sw = ((iw * scale).round() as usize).max(width);
    let scaled = resize_to(img, sh, sw);
    let (x, y) = (centre_offset(sw, width), centre_offset(sh, height));
    crop(&scaled, x, y, height, width)
}

/// Five `side × side` crops of `img` after resizing its shorter side to `side`, in
/// torchvision's `five_crop` order: top-left, top-right, bottom-left, bottom-right, centre.
/// For a landscape query the top and bottom crops coincide, as in DVGB.
pub fn five_crops(img: &RgbImage, side: usize) -> [RgbImage; 5] {
    let r = resize_shorter(img, side);
    let (h, w) = (r.height() as usize, r.width() as usize);
    let (right, bottom) = ((w - side) as u32, (h - side) as u32);
    let (cx, cy) = (centre_offset(w, side), centre_offset(h, side));
    [
        crop(&r, 0, 0, side, side),
        crop(&r, right, 0, side, side),
        crop(&r, 0, bottom, side, side),
        crop(&r, right, bottom, side, side),
        crop(&r, cx, cy, side, side),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An image whose red channel is the column and green channel the row.
    fn coords(h: u32, w: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| image::Rgb([x as u8, y as u8, 0]))
    }

    #[test]
    fn shorter_side_keeps_the_aspect_ratio_like_torchvision() {
        assert_eq!(shorter_side_size(300, 400, 480), (480, 640));
        assert_eq!(shorter_side_size(400, 300, 480), (640, 480));
        // 480 * 250 / 100 = 1200; 480 * 333 / 100 = 1598.4 → truncated to 1598.
        assert_eq!(shorter_side_size(100, 250, 480), (480, 1200));
        assert_eq!(shorter_side_size(100, 333, 480), (480, 1598));
    }

    #[test]
    fn five_crops_of_a_landscape_image_at_its_own_height() {
        // 2 × 4 image, side 2: no resize; left/right halves, top == bottom, centre at x=1.
        let crops = five_crops(&coords(2, 4), 2);
        let first_col: Vec<u8> = crops.iter().map(|c| c.get_pixel(0, 0).0[0]).collect();
        assert_eq!(first_col, vec![0, 2, 0, 2, 1]);
        assert!(crops.iter().all(|c| c.dimensions() == (2, 2)));
        assert_eq!(crops[0], crops[2]);
        assert_eq!(crops[1], crops[3]);
    }

    #[test]
    fn five_crops_of_a_portrait_image() {
        // 5 × 3 image, side 3: top rows 0..3, bottom rows 2..5, centre offset round(1.0) = 1.
        let crops = five_crops(&coords(5, 3), 3);
        let first_row: Vec<u8> = crops.iter().map(|c| c.get_pixel(0, 0).0[1]).collect();
        assert_eq!(first_row, vec![0, 0, 2, 2, 1]);
    }

    #[test]
    fn decode_targets_keep_every_resize_a_downscale() {
        let t = |m| {
            let d = decode_target(m, 240, 320);
            (d.width, d.height)
        };
        assert_eq!(t(TestMethod::HardResize), (320, 240));
        assert_eq!(t(TestMethod::CentralCrop), (320, 240));
        for m in [
            TestMethod::SingleQuery,
            TestMethod::FiveCrops,
            TestMethod::NearestCrop,
            TestMethod::MajorityVoting,
        ] {
            assert_eq!(t(m), (240, 240), "{m}");
        }
        // What those methods then resize a 1/8-scale 12 MP photo (504 × 378) to stays
        // under its size: the shorter side to 240, the central crop's cover of 240 × 320.
        assert!(shorter_side_size(378, 504, 240).0 <= 378);
        let img = RgbImage::new(504, 378);
        assert_eq!(central_crop(&img, 240, 320).dimensions(), (320, 240));
    }

    #[test]
    fn centre_offsets_round_half_to_even() {
        // (3 - 2) / 2 = 0.5 → 0 (Python), (5 - 2) / 2 = 1.5 → 2.
        assert_eq!(centre_offset(3, 2), 0);
        assert_eq!(centre_offset(5, 2), 2);
    }

    #[test]
    fn central_crop_covers_the_target_and_keeps_the_middle() {
        // 2 × 8 → scale max(4/2, 4/8) = 2 → 4 × 16, crop columns 6..10 of the scaled image,
        // i.e. columns 3..5 of the original.
        let img = RgbImage::from_fn(8, 2, |x, _| image::Rgb([if x < 4 { 0 } else { 200 }, 0, 0]));
        let c = central_crop(&img, 4, 4);
        assert_eq!(c.dimensions(), (4, 4));
        assert!(c.get_pixel(0, 0).0[0] < 100 && c.get_pixel(3, 0).0[0] > 100);
        // Already the right size: unchanged.
        let same = coords(3, 4);
        assert_eq!(central_crop(&same, 3, 4), same);
    }
}
