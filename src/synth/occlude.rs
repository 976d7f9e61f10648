//! Transient occluders (cars, vans, pedestrians, boards) placed in front of the camera
//! with plausible perspective, drawn over the scene in image space.

use super::building::Rgb;
use crate::rng::Rng;

const PAINTS: [Rgb; 9] = [
    [0.85, 0.85, 0.85],
    [0.08, 0.08, 0.09],
    [0.55, 0.05, 0.05],
    [0.10, 0.18, 0.45],
    [0.45, 0.46, 0.48],
    [0.80, 0.75, 0.20],
    [0.15, 0.35, 0.20],
    [0.60, 0.60, 0.62],
    [0.90, 0.40, 0.10],
];

/// What an occluder looks like.
pub(crate) enum Kind {
    Car {
        body: Rgb,
    },
    Van {
        body: Rgb,
        stripe: Rgb,
    },
    Person {
        shirt: Rgb,
        trousers: Rgb,
        skin: Rgb,
    },
    Board {
        face: Rgb,
        ink: Rgb,
        seed: u32,
    },
}

/// One occluder: its box in normalised image coordinates (x right, y down, 0..1) and
/// its distance for fogging.
pub(crate) struct Occluder {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
    pub depth: f32,
    pub kind: Kind,
}

/// The camera geometry occluders are projected with.
pub(crate) struct View {
    pub cam_h: f32,
    pub hfov: f32,
    pub pitch: f32,
    /// Image height / width.
    pub aspect: f32,
    /// Camera position across the street and heading (see `render::Camera`).
    pub cam_x: f32,
    pub yaw: f32,
    /// Half-widths of the carriageway and of the whole street (façade to façade).
    pub road: f32,
    pub street: f32,
}

impl View {
    /// Whether a `w`-metre-wide thing at camera-frame (`x`, `z`) stands within `limit` of
    /// the street's centre line (so cars stay on the road, people off the façades).
    fn fits(&self, x: f32, z: f32, w: f32, limit: f32) -> bool {
        let (s, c) = self.yaw.sin_cos();
        (self.cam_x + z * s + x * c).abs() + w * 0.5 < limit
    }
}

impl Occluder {
    /// Colour at normalised image point (`x`, `y`), or `None` where it is see-through.
    pub(crate) fn sample(&self, x: f32, y: f32) -> Option<Rgb> {
        if x < self.x0 || x >= self.x1 || y < self.y0 || y >= self.y1 {
            return None;
        }
        let lx = (x - self.x0) / (self.x1 - self.x0);
        let ly = (y - self.y0) / (self.y1 - self.y0);
        match &self.kind {
            Kind::Car { body } => car(*body, lx, ly),
            Kind::Van { body, stripe } => van(*body, *stripe, lx, ly),
            Kind::Person {
                shirt,
                trousers,
                skin,
            } => person(*shirt, *trousers, *skin, lx, ly),
            Kind::Board { face, ink, seed } => Some(board(*face, *ink, *seed, lx, ly)),
        }
    }
}

const TYRE: Rgb = [0.05, 0.05, 0.05];
const GLASS: Rgb = [0.12, 0.14, 0.17];
const RED: Rgb = [0.75, 0.08, 0.06];

fn wheels(lx: f32, ly: f32, from: f32) -> Option<Option<Rgb>> {
    if ly < from {
        return None;
    }
    Some((!(0.2..=0.8).contains(&lx)).then_some(TYRE))
}

fn car(body: Rgb, lx: f32, ly: f32) -> Option<Rgb> {
    if let Some(w) = wheels(lx, ly, 0.9) {
        return w;
    }
    if ly >= 0.42 {
        if ly < 0.47 && !(0.03..=0.97).contains(&lx) {
            return None;
        }
        let light =
            (0.5..0.6).contains(&ly) && ((0.04..0.18).contains(&lx) || (0.82..0.96).contains(&lx));
        if light {
            return Some(RED);
        }
        if (0.66..0.74).contains(&ly) && (0.4..0.6).contains(&lx) {
            return Some([0.9, 0.9, 0.85]);
        }
        return Some(if ly > 0.8 {
            body.map(|v| v * 0.45)
        } else {
            body
        });
    }
    let half = 0.34 + 0.13 * ((ly - 0.05) / 0.37).max(0.0);
    let dx = (lx - 0.5).abs();
    if ly < 0.05 || dx >= half {
        return None;
    }
    Some(if dx < half - 0.05 && ly > 0.1 && ly < 0.38 {
        GLASS
    } else {
        body
    })
}

fn van(body: Rgb, stripe: Rgb, lx: f32, ly: f32) -> Option<Rgb> {
    if let Some(w) = wheels(lx, ly, 0.9) {
        return w;
    }
    let border = !(0.04..=0.96).contains(&lx) || ly < 0.03 || (0.49..0.51).contains(&lx);
    Some(if border {
        body.map(|v| v * 0.6)
    } else if (0.55..0.62).contains(&ly) {
        stripe
    } else if (0.1..0.3).contains(&ly)
        && (0.1..0.9).contains(&lx)
        && ((0.1..0.46).contains(&lx) || lx > 0.54)
    {
        GLASS
    } else if (0.75..0.82).contains(&ly) && !(0.12..=0.88).contains(&lx) {
        RED
    } else {
        body
    })
}

fn person(shirt: Rgb, trousers: Rgb, skin: Rgb, lx: f32, ly: f32) -> Option<Rgb> {
    let (hx, hy) = ((lx - 0.5) / 0.22, (ly - 0.07) / 0.066);
    if hx * hx + hy * hy < 1.0 {
        return Some(if hy < -0.3 { [0.1, 0.07, 0.05] } else { skin });
    }
    if (0.13..0.55).contains(&ly) {
        // Shoulders slope into the arms.
        let half = 0.33 + 0.17 * ((ly - 0.13) / 0.08).min(1.0);
        return ((lx - 0.5).abs() < half).then_some(shirt);
    }
    if ly >= 0.55 && ((0.2..0.47).contains(&lx) || (0.53..0.8).contains(&lx)) {
        return Some(if ly > 0.96 { TYRE } else { trousers });
    }
    None
}

fn board(face: Rgb, ink: Rgb, seed: u32, lx: f32, ly: f32) -> Rgb {
    if !(0.05..=0.95).contains(&lx) || !(0.05..=0.95).contains(&ly) {
        return [0.2, 0.2, 0.22];
    }
    let row = super::noise::ifloor(ly * 6.0);
    let len = 0.3 + 0.6 * super::noise::hashf(row, 0, seed);
    let f = super::noise::frac(ly * 6.0);
    let line = f > 0.35 && f < 0.65 && lx > 0.1 && lx < 0.1 + len * 0.8;
    if line {
        ink
    } else {
        face
    }
}

fn pick(rng: &mut Rng, p: &[Rgb]) -> Rgb {
    p[rng.below(p.len())]
}

/// Projects a `w × h` metre box standing on the ground at lateral `x`, depth `z`.
fn project(view: &View, x: f32, z: f32, w: f32, h: f32, kind: Kind) -> Occluder {
    let fx = 0.5 / (view.hfov * 0.5).tan();
    let fy = fx / view.aspect;
    let horizon = 0.5 + fy * view.pitch.tan();
    Occluder {
        x0: 0.5 + fx * (x - w * 0.5) / z,
        x1: 0.5 + fx * (x + w * 0.5) / z,
        y0: horizon + fy * (view.cam_h - h) / z,
        y1: horizon + fy * view.cam_h / z,
        depth: z,
        kind,
    }
}

/// One random occluder standing somewhere in view, or `None` if the drawn spot is off
/// the road (cars) or inside a building (people, boards).
fn one(rng: &mut Rng, view: &View) -> Option<Occluder> {
    let r = rng.f32();
    let (near, far, w, h, kind, limit) = if r < 0.45 {
        let kind = Kind::Car {
            body: pick(rng, &PAINTS),
        };
        (
            4.0,
            25.0,
            rng.range_f32(1.65, 1.9),
            rng.range_f32(1.35, 1.6),
            kind,
            view.road - 0.2,
        )
    } else if r < 0.6 {
        let kind = Kind::Van {
            body: pick(rng, &PAINTS),
            stripe: pick(rng, &PAINTS),
        };
        (
            6.0,
            25.0,
            rng.range_f32(2.0, 2.4),
            rng.range_f32(2.1, 2.9),
            kind,
            view.road - 0.2,
        )
    } else if r < 0.9 {
        let kind = Kind::Person {
            shirt: pick(rng, &PAINTS),
            trousers: pick(rng, &PAINTS[..5]),
            skin: pick(
                rng,
                &[[0.85, 0.66, 0.52], [0.6, 0.42, 0.3], [0.35, 0.24, 0.17]],
            ),
        };
        (
            2.5,
            14.0,
            0.5,
            rng.range_f32(1.55, 1.9),
            kind,
            view.street - 0.3,
        )
    } else {
        let kind = Kind::Board {
            face: pick(rng, &PAINTS),
            ink: pick(rng, &PAINTS),
            seed: rng.next_u64() as u32,
        };
        (
            3.0,
            12.0,
            rng.range_f32(1.0, 2.5),
            rng.range_f32(1.2, 2.2),
            kind,
            view.street - 0.3,
        )
    };
    // A spot in the view frustum (a little beyond its sides, so things enter the frame).
    let z = rng.range_f32(near, far);
    let x = z * (view.hfov * 0.5).tan() * rng.range_f32(-1.1, 1.1);
    view.fits(x, z, w, limit)
        .then(|| project(view, x, z, w, h, kind))
}

/// Fraction of the image covered, estimated on a fixed 64×48 grid.
fn coverage(occ: &[Occluder]) -> f32 {
    let (gw, gh) = (64, 48);
    let mut hit = 0;
    for j in 0..gh {
        for i in 0..gw {
            let (x, y) = ((i as f32 + 0.5) / gw as f32, (j as f32 + 0.5) / gh as f32);
            hit += occ.iter().any(|o| o.sample(x, y).is_some()) as usize;
        }
    }
    hit as f32 / (gw * gh) as f32
}

/// Adds occluders until about `target` of the image is covered; nearest first in the
/// result (the order the renderer tests them in).
pub(crate) fn scatter(rng: &mut Rng, view: &View, target: f32) -> Vec<Occluder> {
    let mut occ = Vec::new();
    if target <= 0.0 {
        return occ;
    }
    for _ in 0..48 {
        let Some(o) = one(rng, view) else { continue };
        let mut trial: Vec<Occluder> = std::mem::take(&mut occ);
        trial.push(o);
        let cov = coverage(&trial);
        // Skip an occluder that alone would overshoot the target by far (a van at 4 m).
        if cov > target * 1.6 + 0.04 {
            trial.pop();
            occ = trial;
            continue;
        }
        occ = trial;
        if cov >= target {
            break;
        }
    }
    occ.sort_by(|a, b| a.depth.total_cmp(&b.depth));
    occ
}
