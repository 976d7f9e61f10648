//! `--augment`: data augmentation of the training queries as the benchmark does it (its
//! `query_transform`, thesis Figure 4.3): ColorJitter, RandomPerspective, RandomResizedCrop
//! (scale `(1 − x, 1)`, back to the network's size), RandomRotation, in that order, on each
//! query each time it is drawn; and a horizontal flip of the whole step (every query,
//! positive and negative) with probability `hflip`. Each transform follows torchvision's
//! definition on float tensors ([`color`], [`geometry`]); the random parameters are drawn
//! as torchvision draws them, from vgloc's own generator.

pub mod color;
pub mod geometry;

use anyhow::{bail, ensure, Context, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::model::resize::resize_rgb;
use crate::rng::Rng;

/// An RGB picture as floats in [0, 1], interleaved, row after row.
#[derive(Debug, Clone, PartialEq)]
pub struct Picture {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// `3 × width × height` values.
    pub data: Vec<f32>,
}

impl Picture {
    /// `img`'s samples / 255.
    pub fn from_rgb(img: &RgbImage) -> Picture {
        Picture {
            width: img.width() as usize,
            height: img.height() as usize,
            data: img.as_raw().iter().map(|&v| f32::from(v) / 255.0).collect(),
        }
    }

    /// Rounded back to 8 bits.
    pub fn to_rgb(&self) -> RgbImage {
        let raw = self
            .data
            .iter()
            .map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8)
            .collect();
        RgbImage::from_raw(self.width as u32, self.height as u32, raw)
            .expect("a picture holds 3 values per pixel")
    }
}

/// The transforms and their strengths (DVGB's flags; 0 leaves a transform out).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Augment {
    /// ColorJitter brightness: factor in [max(0, 1 − x), 1 + x].
    pub brightness: f32,
    /// ColorJitter contrast, likewise.
    pub contrast: f32,
    /// ColorJitter saturation, likewise.
    pub saturation: f32,
    /// ColorJitter hue: shift in [−x, x] of a turn, x ≤ 0.5.
    pub hue: f32,
    /// RandomPerspective distortion scale (applied with probability 0.5, as torchvision).
    pub perspective: f32,
    /// RandomResizedCrop: area scale in (1 − x, 1), aspect ratio in (3/4, 4/3).
    pub crop: f32,
    /// RandomRotation: angle in [−x, x] degrees.
    pub rotation: f32,
    /// Probability of flipping a whole step horizontally.
    pub hflip: f32,
}

/// What `--augment` accepts.
const NAMES: &str = "brightness, contrast, saturation, hue, perspective, crop, rotation, hflip";

impl std::str::FromStr for Augment {
    type Err = anyhow::Error;

    /// `name=value,…`, e.g. `contrast=2,hflip=0.5`.
    fn from_str(s: &str) -> Result<Augment> {
        let mut a = Augment::default();
        for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
            let (name, value) = part
                .split_once('=')
                .with_context(|| format!("--augment: `{part}` is not name=value ({NAMES})"))?;
            let v: f32 = value
                .trim()
                .parse()
                .with_context(|| format!("--augment {name}: `{value}` is not a number"))?;
            ensure!(
                v.is_finite() && v >= 0.0,
                "--augment {name}: {v} must be ≥ 0"
            );
            let slot = match name.trim() {
                "brightness" => &mut a.brightness,
                "contrast" => &mut a.contrast,
                "saturation" => &mut a.saturation,
                "hue" => &mut a.hue,
                "perspective" => &mut a.perspective,
                "crop" => &mut a.crop,
                "rotation" => &mut a.rotation,
                "hflip" => &mut a.hflip,
                other => bail!("--augment: unknown transform `{other}` (known: {NAMES})"),
            };
            *slot = v;
        }
        for (name, v, most) in [
            ("hue", a.hue, 0.5),
            ("perspective", a.perspective, 1.0),
            ("crop", a.crop, 1.0),
            ("hflip", a.hflip, 1.0),
        ] {
            ensure!(v <= most, "--augment {name}: {v} must be at most {most}");
        }
        ensure!(a.crop < 1.0, "--augment crop: 1 would allow an empty crop");
        Ok(a)
    }
}

impl Augment {
    /// Whether a query's pixels change (so it must go through the backbone each time).
    pub fn changes_queries(&self) -> bool {
        [
            self.brightness,
            self.contrast,
            self.saturation,
            self.hue,
            self.perspective,
            self.crop,
            self.rotation,
        ]
        .iter()
        .any(|&v| v > 0.0)
    }

    /// Whether a step is flipped: drawn once per step.
    pub fn flip(&self, rng: &mut Rng) -> bool {
        self.hflip > 0.0 && rng.f32() < self.hflip
    }

    /// The query transform on `img`, ending at the network's `width × height` (the crop
    /// resizes to it; without a crop the picture keeps its size for the usual resize).
    pub fn query(&self, img: &RgbImage, width: usize, height: usize, rng: &mut Rng) -> RgbImage {
        let mut p = Picture::from_rgb(img);
        self.jitter(&mut p, rng);
        if self.perspective > 0.0 && rng.f32() < 0.5 {
            let (start, end) = perspective_points(p.width, p.height, self.perspective, rng);
            p = geometry::perspective(&p, start, end);
        }
        if self.crop > 0.0 {
            let (top, left, h, w) = crop_window(p.width, p.height, 1.0 - self.crop, rng);
            let window = geometry::crop(&p, top, left, h, w).to_rgb();
            p = Picture::from_rgb(&resize_rgb(&window, width as u32, height as u32));
        }
        if self.rotation > 0.0 {
            p = geometry::rotate(&p, rng.range_f32(-self.rotation, self.rotation));
        }
        p.to_rgb()
    }

    /// ColorJitter: the four operations in a random order, each with its random factor.
    fn jitter(&self, p: &mut Picture, rng: &mut Rng) {
        let mut order = [0, 1, 2, 3];
        rng.shuffle(&mut order);
        let factor = |x: f32, rng: &mut Rng| rng.range_f32((1.0 - x).max(0.0), 1.0 + x);
        for op in order {
            match op {
                0 if self.brightness > 0.0 => color::brightness(p, factor(self.brightness, rng)),
                1 if self.contrast > 0.0 => color::contrast(p, factor(self.contrast, rng)),
                2 if self.saturation > 0.0 => color::saturation(p, factor(self.saturation, rng)),
                3 if self.hue > 0.0 => color::hue(p, rng.range_f32(-self.hue, self.hue)),
                _ => {}
            }
        }
    }
}

/// `RandomPerspective.get_params`: the image's corners and where each moves, inward by up
/// to `distortion` of half the side.
fn perspective_points(
    width: usize,
    height: usize,
    distortion: f32,
    rng: &mut Rng,
) -> ([[f64; 2]; 4], [[f64; 2]; 4]) {
    let (hw, hh) = (
        (distortion * (width / 2) as f32) as usize,
        (distortion * (height / 2) as f32) as usize,
    );
    // torch.randint(lo, hi): lo ≤ v < hi.
    let mut between = |lo: usize, hi: usize| (lo + rng.below(hi - lo)) as f64;
    let (w, h) = (width, height);
    let end = [
        [between(0, hw + 1), between(0, hh + 1)],
        [between(w - hw - 1, w), between(0, hh + 1)],
        [between(w - hw - 1, w), between(h - hh - 1, h)],
        [between(0, hw + 1), between(h - hh - 1, h)],
    ];
    let (wf, hf) = ((w - 1) as f64, (h - 1) as f64);
    let start = [[0.0, 0.0], [wf, 0.0], [wf, hf], [0.0, hf]];
    (start, end)
}

/// `RandomResizedCrop.get_params` with scale `(min_scale, 1)` and ratio `(3/4, 4/3)`: `(top,
/// left, height, width)`.
fn crop_window(
    width: usize,
    height: usize,
    min_scale: f32,
    rng: &mut Rng,
) -> (usize, usize, usize, usize) {
    let area = (width * height) as f32;
    let (lo, hi) = ((3.0f32 / 4.0).ln(), (4.0f32 / 3.0).ln());
    for _ in 0..10 {
        let target = area * rng.range_f32(min_scale, 1.0);
        let ratio = rng.range_f32(lo, hi).exp();
        let w = (target * ratio).sqrt().round() as usize;
        let h = (target / ratio).sqrt().round() as usize;
        if 0 < w && w <= width && 0 < h && h <= height {
            let top = rng.below(height - h + 1);
            let left = rng.below(width - w + 1);
            return (top, left, h, w);
        }
    }
    // torchvision's fallback: the centre crop at the nearest allowed ratio.
    let in_ratio = width as f32 / height as f32;
    let (w, h) = if in_ratio < 3.0 / 4.0 {
        (width, (width as f32 / (3.0 / 4.0)).round() as usize)
    } else if in_ratio > 4.0 / 3.0 {
        ((height as f32 * (4.0 / 3.0)).round() as usize, height)
    } else {
        (width, height)
    };
    let (w, h) = (w.min(width), h.min(height));
    ((height - h) / 2, (width - w) / 2, h, w)
}

#[cfg(test)]
mod tests;
