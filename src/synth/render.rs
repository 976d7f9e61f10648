//! The street renderer: a pinhole camera ray-cast against a 2.5D street (two façade
//! planes, the ground and upright objects), with adaptive 2×2 supersampling.
//!
//! Every ray of one image column shares its horizontal direction, so the wall and object
//! intersections are found once per column; each sample then only picks its height.

use super::building::{Building, Rgb};
use super::city::{Street, MARGIN};
use super::facade;
use super::noise::{add, fbm, frac, mix, mul, tint, value, wrap};
use super::occlude::Occluder;
use super::photo::Conditions;
use super::props::{self, Hit};
use rayon::prelude::*;

/// Supersampling factor per axis.
const SS: usize = 2;
/// Corner colours differing by more than this (any channel) trigger supersampling.
const REFINE: f32 = 0.04;
/// Nothing further than this (metres, horizontally) is drawn; fog hides the cut.
const FAR: f32 = 160.0;

/// A camera pose in street coordinates.
pub(crate) struct Camera {
    pub x: f32,
    pub y: f32,
    pub h: f32,
    /// Heading, radians from the street's +y axis towards +x.
    pub yaw: f32,
    pub hfov: f32,
    pub pitch: f32,
}

struct Wall<'a> {
    tau: f32,
    /// Horizontal distance and its fog transmittance (constant down a column).
    dist: f32,
    clear: f32,
    side: usize,
    b: &'a Building,
    lu: f32,
}

struct Column<'a> {
    rx: f32,
    ry: f32,
    rlen: f32,
    heading: f32,
    wall: Option<Wall<'a>>,
    hits: Vec<Hit<'a>>,
}

/// Everything one render needs.
pub(crate) struct Scene<'a> {
    pub street: &'a Street,
    pub cam: &'a Camera,
    pub cond: &'a Conditions,
    pub occluders: &'a [Occluder],
}

fn column<'a>(st: &'a Street, cam: &Camera, cond: &Conditions, a: f32) -> Column<'a> {
    let (sy, cy) = cam.yaw.sin_cos();
    // Unnormalised ray: forward + a·right, so its parameter is the camera depth.
    let (rx, ry) = (sy + a * cy, cy - a * sy);
    let rlen = (1.0 + a * a).sqrt();
    let mut wall = None;
    let hw = st.half_width;
    let (tau, side) = if rx > 1e-6 {
        ((hw - cam.x) / rx, 1)
    } else if rx < -1e-6 {
        ((-hw - cam.x) / rx, 0)
    } else {
        (f32::INFINITY, 0)
    };
    if tau * rlen < FAR {
        let u = cam.y + tau * ry;
        let bs = &st.sides[side];
        let i = bs.partition_point(|b| b.u1 <= u);
        if u > -MARGIN && i < bs.len() {
            let dist = tau * rlen;
            let clear = (-dist / cond.fog_dist).exp();
            wall = Some(Wall {
                tau,
                dist,
                clear,
                side,
                b: &bs[i],
                lu: u - bs[i].u0,
            });
        }
    }
    let hits = props::hits(st, cam, rx, ry, rlen, FAR);
    Column {
        rx,
        ry,
        rlen,
        heading: cam.yaw + a.atan(),
        wall,
        hits,
    }
}

fn ground(st: &Street, cond: &Conditions, x: f32, y: f32, fp: f32) -> Rgb {
    let curb = st.half_width - st.sidewalk;
    let ax = x.abs();
    let fine = (1.0 - fp / 0.12).max(0.0);
    let mut c = if ax < curb {
        let mut c = mul(st.road, 0.85 + 0.3 * value(x * 0.6, y * 0.6, st.seed));
        if value(x * 0.12, y * 0.12, st.seed ^ 9) > 0.78 {
            c = mul(c, 0.8);
        }
        let paint = [0.85, 0.85, 0.8];
        let dash = ax < 0.08 && wrap(y, 6.0) < 3.0;
        let edge = (curb - 0.4..curb - 0.25).contains(&ax);
        let zebra =
            (y < -2.0 && y > -7.0 || y > st.length + 2.0 && y < st.length + 7.0) && frac(x) < 0.5;
        if dash || edge || zebra {
            c = mix(c, paint, 0.3 + 0.7 * fine.max(0.4));
        }
        c
    } else if ax < curb + 0.15 {
        [0.7, 0.7, 0.68]
    } else {
        let tile = (wrap(x, 0.6) < 0.04 || wrap(y, 0.6) < 0.04) as i32 as f32;
        mul(
            st.pavement,
            (0.92 + 0.14 * value(x * 1.5, y * 1.5, st.seed ^ 5)) * (1.0 - 0.15 * tile * fine),
        )
    };
    if cond.snow > 0.0 {
        let patch = value(x * 0.8, y * 0.8, st.seed ^ 77);
        let amount = cond.snow * if ax < curb { 0.6 } else { 1.0 } * (0.6 + 0.6 * patch);
        c = mix(c, [0.92, 0.93, 0.96], amount.min(1.0));
    }
    let shadowed =
        cond.shadow_width > 0.0 && x * cond.shadow_side > st.half_width - cond.shadow_width;
    mul(
        tint(c, cond.sun),
        if shadowed {
            cond.shadow_light
        } else {
            cond.ground_light
        },
    )
}

fn sky(cond: &Conditions, k: f32, heading: f32) -> Rgb {
    let t = (k / 0.7).clamp(0.0, 1.0).sqrt();
    let c = mix(cond.sky_horizon, cond.sky_top, t);
    if cond.cloud_cover <= 0.0 {
        return c;
    }
    let n = fbm(heading * 5.0, k * 9.0 - 3.0, cond.cloud_seed);
    let m = ((n - (1.0 - cond.cloud_cover) * 0.7) / 0.2).clamp(0.0, 1.0);
    mix(c, cond.cloud, m * 0.85)
}

fn fogged(cond: &Conditions, c: Rgb, dist: f32) -> Rgb {
    mix(cond.fog, c, (-dist / cond.fog_dist).exp())
}

/// Shades one sample: `k` is the ray's elevation slope, (`ix`, `iy`) normalised image coords.
fn sample(sc: &Scene, occ: &[&Occluder], col: &Column, k: f32, ix: f32, iy: f32, f: f32) -> Rgb {
    let (cam, cond, st) = (sc.cam, sc.cond, sc.street);
    let ground_tau = if k < -1e-6 { -cam.h / k } else { f32::INFINITY };
    let wall_tau = col.wall.as_ref().map_or(f32::INFINITY, |w| w.tau);
    let wall_hit = col
        .wall
        .as_ref()
        .filter(|w| w.tau < ground_tau && cam.h + k * w.tau <= w.b.height);
    let surface_tau = if ground_tau < wall_tau {
        ground_tau
    } else if wall_hit.is_some() {
        wall_tau
    } else {
        f32::INFINITY
    };
    // The nearest occluder in front of the surface (they are sorted by depth), then any
    // street object in front of that.
    let occluder = occ
        .iter()
        .filter(|o| o.depth < surface_tau)
        .find_map(|o| o.sample(ix, iy).map(|c| (c, o.depth)));
    let limit = occluder.map_or(surface_tau, |o| o.1);
    for hit in col.hits.iter().take_while(|h| h.front < limit) {
        if let Some((c, glow)) = props::shade(hit, cam.h + k * hit.tau, cond) {
            let lit = if glow {
                c
            } else {
                mul(tint(c, cond.sun), cond.ground_light)
            };
            return fogged(cond, lit, hit.tau * col.rlen);
        }
    }
    if let Some((c, depth)) = occluder {
        return fogged(
            cond,
            mul(tint(c, cond.sun), cond.ground_light),
            depth * col.rlen,
        );
    }
    if let Some(w) = wall_hit {
        let z = cam.h + k * w.tau;
        let s = facade::shade(w.b, w.lu, z, w.dist / f, cond.night);
        let ao = 0.85 + 0.15 * (z / 1.5).min(1.0);
        let lit = if s.glow {
            s.colour
        } else {
            mul(tint(s.colour, cond.sun), cond.wall_light[w.side] * ao)
        };
        return mix(cond.fog, lit, w.clear);
    }
    if ground_tau.is_finite() {
        let dist = ground_tau * col.rlen;
        if dist < FAR {
            let (x, y) = (cam.x + ground_tau * col.rx, cam.y + ground_tau * col.ry);
            // The ground is seen at a grazing angle: its footprint grows as 1/|k|.
            return fogged(
                cond,
                ground(st, cond, x, y, dist / (f * -k).max(1e-3)),
                dist,
            );
        }
        return cond.fog;
    }
    sky(cond, k, col.heading)
}

/// Occluders that may cover normalised image rows `y0..=y1`.
fn occluders_between<'a>(sc: &'a Scene, y0: f32, y1: f32) -> Vec<&'a Occluder> {
    sc.occluders
        .iter()
        .filter(|o| o.y1 >= y0 && o.y0 <= y1)
        .collect()
}

/// Renders a linear RGB `w × h` image (row-major), rows in parallel.
///
/// Adaptive supersampling: the pixel corners are shaded first (one sample per pixel,
/// shared by neighbours); a pixel whose corners agree is their average, and only a pixel
/// with contrast inside gets a 2×2 grid of its own samples. Sample coordinates are on the
/// `SS`-times finer grid, where `f` is the focal length.
pub(crate) fn render(sc: &Scene, w: usize, h: usize) -> Vec<Rgb> {
    let (sw, sh) = (w * SS, h * SS);
    let f = sw as f32 * 0.5 / (sc.cam.hfov * 0.5).tan();
    let cy = sh as f32 * 0.5 + f * sc.cam.pitch.tan();
    let col_at = |x: f32| column(sc.street, sc.cam, sc.cond, (x - sw as f32 * 0.5) / f);
    let corner_cols: Vec<Column> = (0..=w).map(|i| col_at((i * SS) as f32)).collect();
    let cols: Vec<Column> = (0..sw).map(|i| col_at(i as f32 + 0.5)).collect();
    let at = |occ: &[&Occluder], col: &Column, x: f32, v: f32| {
        sample(sc, occ, col, (cy - v) / f, x / sw as f32, v / sh as f32, f)
    };
    let corners: Vec<Vec<Rgb>> = (0..=h)
        .into_par_iter()
        .map(|j| {
            let v = (j * SS) as f32;
            let occ = occluders_between(sc, j as f32 / h as f32, j as f32 / h as f32);
            corner_cols
                .iter()
                .enumerate()
                .map(|(i, col)| at(&occ, col, (i * SS) as f32, v))
                .collect()
        })
        .collect();
    let mut out = vec![[0.0f32; 3]; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(py, row)| {
        let occ = occluders_between(sc, py as f32 / h as f32, (py + 1) as f32 / h as f32);
        let (top, bottom) = (&corners[py], &corners[py + 1]);
        for (px, o) in row.iter_mut().enumerate() {
            let c4 = [top[px], top[px + 1], bottom[px], bottom[px + 1]];
            let spread = (0..3)
                .map(|ch| {
                    let (lo, hi) = c4.iter().fold((f32::MAX, f32::MIN), |(lo, hi), c| {
                        (lo.min(c[ch]), hi.max(c[ch]))
                    });
                    hi - lo
                })
                .fold(0.0, f32::max);
            *o = if spread < REFINE {
                mul(c4.iter().fold([0.0; 3], |a, c| add(a, *c)), 0.25)
            } else {
                let mut acc = [0.0f32; 3];
                for sy in 0..SS {
                    for sx in 0..SS {
                        let i = px * SS + sx;
                        acc = add(
                            acc,
                            at(&occ, &cols[i], i as f32 + 0.5, (py * SS + sy) as f32 + 0.5),
                        );
                    }
                }
                mul(acc, 1.0 / (SS * SS) as f32)
            };
        }
    });
    out
}
