//! Capture conditions: scene lighting (time of day, season, weather) and the camera's
//! own processing (exposure, gamma, colour cast, blur, vignetting, sensor noise).

use super::building::Rgb;
use super::facade::Night;
use crate::rng::Rng;

/// Scene lighting and atmosphere for one photo.
pub(crate) struct Conditions {
    pub sky_top: Rgb,
    pub sky_horizon: Rgb,
    pub cloud: Rgb,
    pub cloud_cover: f32,
    pub cloud_seed: u32,
    /// Colour of the light on lit surfaces.
    pub sun: Rgb,
    /// Light on the left and right façades (one side may be in shadow).
    pub wall_light: [f32; 2],
    pub ground_light: f32,
    pub shadow_light: f32,
    /// Which side (-1 left, +1 right) casts its shadow on the street, and how far (m).
    pub shadow_side: f32,
    pub shadow_width: f32,
    pub fog: Rgb,
    pub fog_dist: f32,
    pub night: Option<Night>,
    /// Foliage colour multiplier and the fraction of the crown still in leaf.
    pub foliage: Rgb,
    pub leaf_density: f32,
    /// Snow cover on the ground, 0..1.
    pub snow: f32,
}

fn jit(rng: &mut Rng, c: Rgb, a: f32) -> Rgb {
    c.map(|v| (v * rng.range_f32(1.0 - a, 1.0 + a)).clamp(0.0, 1.0))
}

/// A clear day with the sun on one side of the street.
fn sunny(rng: &mut Rng) -> Conditions {
    let lit = rng.range_f32(1.0, 1.15);
    let shade = rng.range_f32(0.55, 0.75);
    let side = if rng.f32() < 0.5 { -1.0 } else { 1.0 };
    let horizon = jit(rng, [0.78, 0.84, 0.92], 0.05);
    Conditions {
        sky_top: jit(rng, [0.32, 0.52, 0.85], 0.1),
        sky_horizon: horizon,
        cloud: [0.95, 0.95, 0.96],
        cloud_cover: rng.range_f32(0.05, 0.45),
        cloud_seed: rng.next_u64() as u32,
        sun: jit(rng, [1.0, 0.97, 0.9], 0.03),
        wall_light: if side > 0.0 {
            [lit, shade]
        } else {
            [shade, lit]
        },
        ground_light: lit * 0.95,
        shadow_light: shade,
        shadow_side: side,
        shadow_width: rng.range_f32(2.0, 9.0),
        fog: horizon,
        fog_dist: rng.range_f32(300.0, 600.0),
        night: None,
        foliage: [1.0, 1.0, 1.0],
        leaf_density: 1.0,
        snow: 0.0,
    }
}

/// The database's conditions: a clear day, drawn once per street.
pub(crate) fn database(rng: &mut Rng) -> Conditions {
    sunny(rng)
}

/// A query's conditions: another time of day, season or weather than the database.
pub(crate) fn query(rng: &mut Rng) -> Conditions {
    let mut c = sunny(rng);
    // Mostly daytime variations; night and thick fog are the rarer, hardest cases.
    match [0, 0, 1, 1, 2, 2, 3, 4, 5, 5][rng.below(10)] {
        0 => {
            // Overcast: flat light, grey sky, no cast shadows.
            let grey = rng.range_f32(0.62, 0.8);
            c.sky_top = jit(rng, [grey, grey, grey * 1.04], 0.04);
            c.sky_horizon = jit(rng, [grey + 0.1, grey + 0.1, grey + 0.12], 0.03);
            c.cloud = [grey * 0.9; 3];
            c.cloud_cover = 0.8;
            c.wall_light = [rng.range_f32(0.72, 0.85), rng.range_f32(0.72, 0.85)];
            c.ground_light = 0.8;
            c.shadow_width = 0.0;
            c.fog = c.sky_horizon;
            c.fog_dist = rng.range_f32(180.0, 350.0);
        }
        1 => {} // Another sunny day, sun on a random side.
        2 => {
            // Golden hour: warm low sun, long shadows, orange horizon.
            c.sky_top = jit(rng, [0.30, 0.36, 0.62], 0.1);
            c.sky_horizon = jit(rng, [0.96, 0.66, 0.42], 0.08);
            c.cloud = [0.98, 0.72, 0.55];
            c.sun = jit(rng, [1.15, 0.84, 0.58], 0.05);
            c.shadow_width = rng.range_f32(8.0, 30.0);
            c.fog = c.sky_horizon;
        }
        3 => {
            // Dusk/night: dark ambient, lit windows and shop signs, glowing lamps.
            c.sky_top = jit(rng, [0.02, 0.03, 0.09], 0.2);
            c.sky_horizon = jit(rng, [0.14, 0.11, 0.18], 0.2);
            c.cloud = [0.1, 0.1, 0.13];
            c.sun = jit(rng, [0.32, 0.33, 0.45], 0.15);
            c.wall_light = [1.0, 1.0];
            c.ground_light = 1.0;
            c.shadow_width = 0.0;
            c.fog = c.sky_horizon;
            c.fog_dist = rng.range_f32(120.0, 250.0);
            c.night = Some(Night {
                lit_prob: rng.range_f32(0.15, 0.5),
                seed: rng.next_u64() as u32,
            });
        }
        4 => {
            // Fog/haze: distance fades quickly to grey.
            let g = rng.range_f32(0.7, 0.85);
            c.fog = [g, g, g + 0.02];
            c.sky_top = c.fog;
            c.sky_horizon = c.fog;
            c.cloud_cover = 0.0;
            c.fog_dist = rng.range_f32(50.0, 110.0);
            c.wall_light = [0.8, 0.8];
            c.shadow_width = 0.0;
        }
        _ => {
            // Winter: bare trees, snow on the ground, pale sky.
            c.sky_horizon = jit(rng, [0.86, 0.88, 0.9], 0.03);
            c.sky_top = jit(rng, [0.6, 0.68, 0.8], 0.08);
            c.leaf_density = rng.range_f32(0.0, 0.3);
            c.foliage = [1.6, 1.1, 0.8];
            c.snow = rng.range_f32(0.5, 0.95);
            c.fog = c.sky_horizon;
        }
    }
    if c.snow == 0.0 && rng.f32() < 0.3 {
        // Autumn foliage.
        c.foliage = jit(rng, [2.2, 1.3, 0.6], 0.15);
        c.leaf_density = rng.range_f32(0.6, 1.0);
    }
    c
}

/// The camera's processing of one photo.
pub(crate) struct PhotoFx {
    /// Auto-exposure target: the mean linear luminance the frame is scaled to.
    pub key: f32,
    pub gamma: f32,
    pub cast: Rgb,
    /// Gaussian blur sigma, in pixels of a 320-pixel-wide frame.
    pub blur: f32,
    pub noise: f32,
    pub vignette: f32,
}

impl PhotoFx {
    /// A well-exposed, clean database capture.
    pub(crate) fn database(rng: &mut Rng) -> PhotoFx {
        PhotoFx {
            key: rng.range_f32(0.40, 0.46),
            gamma: rng.range_f32(0.95, 1.05),
            cast: [0; 3].map(|_| rng.range_f32(0.97, 1.03)),
            blur: rng.range_f32(0.0, 0.4),
            noise: rng.range_f32(0.5, 1.5) / 255.0,
            vignette: rng.range_f32(0.0, 0.1),
        }
    }

    /// A phone-like query capture: its own exposure key, tone curve and colour cast;
    /// night shots stay darker and get more noise.
    pub(crate) fn query(rng: &mut Rng, night: bool) -> PhotoFx {
        PhotoFx {
            key: if night {
                rng.range_f32(0.18, 0.3)
            } else {
                rng.range_f32(0.3, 0.55)
            },
            gamma: rng.range_f32(0.8, 1.25),
            cast: [0; 3].map(|_| rng.range_f32(0.87, 1.13)),
            blur: rng.range_f32(0.0, 1.6),
            noise: rng.range_f32(2.0, 7.0) / 255.0 * if night { 2.0 } else { 1.0 },
            vignette: rng.range_f32(0.0, 0.35),
        }
    }

    /// Applies the processing to a linear `w × h` buffer and quantises it to 8 bits;
    /// `rng` drives the sensor noise, consumed in raster order.
    pub(crate) fn develop(
        &self,
        mut buf: Vec<Rgb>,
        w: usize,
        h: usize,
        rng: &mut Rng,
    ) -> image::RgbImage {
        // Blur is specified for a 320-pixel-wide frame, so it looks alike at every size.
        let sigma = self.blur * w as f32 / 320.0;
        if sigma > 0.05 {
            buf = blur(&buf, w, h, sigma);
        }
        // Auto-exposure, as any camera does: scale the frame's mean luminance to the key.
        let mean = buf
            .iter()
            .map(|c| 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2])
            .sum::<f32>()
            / buf.len() as f32;
        let exposure = (self.key / mean.max(1e-4)).clamp(0.3, 4.0);
        // The tone curve x^gamma, tabulated: one powf per channel would dominate the cost.
        const LUT: usize = 1024;
        let lut: Vec<f32> = (0..=LUT)
            .map(|i| (i as f32 * 2.0 / LUT as f32).powf(self.gamma))
            .collect();
        let tone = |x: f32| {
            let t = x.clamp(0.0, 2.0) * (LUT as f32 / 2.0);
            let i = (t as usize).min(LUT - 1);
            lut[i] + (lut[i + 1] - lut[i]) * (t - i as f32)
        };
        let mut img = image::RgbImage::new(w as u32, h as u32);
        let (cx, cy) = (w as f32 * 0.5, h as f32 * 0.5);
        let r2max = cx * cx + cy * cy;
        for (i, (p, c)) in img.pixels_mut().zip(&buf).enumerate() {
            let (x, y) = ((i % w) as f32 + 0.5 - cx, (i / w) as f32 + 0.5 - cy);
            let v = 1.0 - self.vignette * (x * x + y * y) / r2max;
            for ((out, lin), cast) in p.0.iter_mut().zip(c).zip(self.cast) {
                let val = tone(lin * exposure * cast * v) + self.noise * gauss(rng);
                *out = (val.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
            }
        }
        img
    }
}

/// Approximately standard-normal sensor noise: the sum of four 16-bit uniforms from one
/// draw (Irwin–Hall), much cheaper than Box–Muller and plenty for pixel noise.
fn gauss(rng: &mut Rng) -> f32 {
    let r = rng.next_u64();
    let s = (r & 0xFFFF) + ((r >> 16) & 0xFFFF) + ((r >> 32) & 0xFFFF) + (r >> 48);
    (s as f32 / 65_536.0 - 2.0) * 3.0f32.sqrt()
}

/// Separable Gaussian blur with clamped edges.
fn blur(buf: &[Rgb], w: usize, h: usize, sigma: f32) -> Vec<Rgb> {
    let r = (sigma * 2.5).ceil() as i64;
    let mut k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= sum);
    let pass = |src: &[Rgb], horizontal: bool| -> Vec<Rgb> {
        let mut out = vec![[0.0; 3]; src.len()];
        for y in 0..h {
            for x in 0..w {
                let mut acc = [0.0f32; 3];
                for (j, kv) in k.iter().enumerate() {
                    let o = j as i64 - r;
                    let (sx, sy) = if horizontal {
                        ((x as i64 + o).clamp(0, w as i64 - 1) as usize, y)
                    } else {
                        (x, (y as i64 + o).clamp(0, h as i64 - 1) as usize)
                    };
                    let s = src[sy * w + sx];
                    acc = [acc[0] + s[0] * kv, acc[1] + s[1] * kv, acc[2] + s[2] * kv];
                }
                out[y * w + x] = acc;
            }
        }
        out
    };
    let tmp = pass(buf, true);
    pass(&tmp, false)
}
