//! ColorJitter's four operations as torchvision defines them on float images
//! (`transforms/_functional_tensor.py`): each blends the image with a reference (black, the
//! mean grey, the per-pixel grey) or turns its hue, and clamps to [0, 1].

use super::Picture;

/// torchvision's `rgb_to_grayscale` weights (ITU-R 601-2 luma).
const LUMA: [f32; 3] = [0.2989, 0.587, 0.114];

fn grey(px: &[f32]) -> f32 {
    LUMA[0] * px[0] + LUMA[1] * px[1] + LUMA[2] * px[2]
}

/// `_blend`: `ratio · a + (1 − ratio) · b`, clamped to [0, 1].
fn blend(a: f32, b: f32, ratio: f32) -> f32 {
    (ratio * a + (1.0 - ratio) * b).clamp(0.0, 1.0)
}

/// `adjust_brightness`: blends with black.
pub fn brightness(p: &mut Picture, factor: f32) {
    for v in &mut p.data {
        *v = blend(*v, 0.0, factor);
    }
}

/// `adjust_contrast`: blends with the image's mean grey.
pub fn contrast(p: &mut Picture, factor: f32) {
    let n = (p.data.len() / 3).max(1);
    let mean = p.data.chunks(3).map(|px| f64::from(grey(px))).sum::<f64>() / n as f64;
    let mean = mean as f32;
    for v in &mut p.data {
        *v = blend(*v, mean, factor);
    }
}

/// `adjust_saturation`: blends each pixel with its own grey.
pub fn saturation(p: &mut Picture, factor: f32) {
    for px in p.data.chunks_mut(3) {
        let g = grey(px);
        for v in px {
            *v = blend(*v, g, factor);
        }
    }
}

/// `adjust_hue`: turns the hue by `shift` of a full turn (−0.5 … 0.5) in HSV.
pub fn hue(p: &mut Picture, shift: f32) {
    for px in p.data.chunks_mut(3) {
        let [h, s, v] = rgb_to_hsv([px[0], px[1], px[2]]);
        let h = (h + shift).rem_euclid(1.0);
        px.copy_from_slice(&hsv_to_rgb([h, s, v]));
    }
}

/// `_rgb2hsv`: hue in [0, 1).
fn rgb_to_hsv([r, g, b]: [f32; 3]) -> [f32; 3] {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let chroma = max - min;
    let flat = max == min;
    let s = chroma / if flat { 1.0 } else { max };
    let d = if flat { 1.0 } else { chroma };
    let (rc, gc, bc) = ((max - r) / d, (max - g) / d, (max - b) / d);
    let h = if max == r {
        bc - gc
    } else if max == g {
        2.0 + rc - bc
    } else {
        4.0 + gc - rc
    };
    // torch.fmod(h / 6 + 1, 1): h / 6 + 1 is positive here.
    [(h / 6.0 + 1.0) % 1.0, s, max]
}

/// `_hsv2rgb`.
fn hsv_to_rgb([h, s, v]: [f32; 3]) -> [f32; 3] {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let p = (v * (1.0 - s)).clamp(0.0, 1.0);
    let q = (v * (1.0 - s * f)).clamp(0.0, 1.0);
    let t = (v * (1.0 - s * (1.0 - f))).clamp(0.0, 1.0);
    match (i as i32).rem_euclid(6) {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}
