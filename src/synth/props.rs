//! Street furniture seen along one image column: which trees, lamps and signs the
//! column's rays meet, and their colour at a given height.

use super::building::Rgb;
use super::city::{ObjectKind, Street};
use super::noise::{mul, tint, value};
use super::photo::Conditions;
use super::render::Camera;

/// The part of an object a ray meets; heights in metres above the ground.
pub(crate) enum Shape<'a> {
    Trunk {
        top: f32,
    },
    Canopy {
        zc: f32,
        r: f32,
        tint: Rgb,
        seed: u32,
    },
    Pole {
        top: f32,
    },
    Head {
        lo: f32,
        hi: f32,
    },
    Plate {
        lo: f32,
        hi: f32,
        fu: f32,
        kind: &'a ObjectKind,
    },
}

/// One object part met by a column's rays.
pub(crate) struct Hit<'a> {
    /// Camera depth used for ordering (front surface) and for heights (centre).
    pub front: f32,
    pub tau: f32,
    /// Signed horizontal offset of the ray from the object's axis, metres.
    pub d: f32,
    pub shape: Shape<'a>,
}

/// The objects met by the column ray `cam + t·(rx, ry)` (`rlen` = its length per unit
/// camera depth) within `far` metres, nearest first.
pub(crate) fn hits<'a>(
    st: &'a Street,
    cam: &Camera,
    rx: f32,
    ry: f32,
    rlen: f32,
    far: f32,
) -> Vec<Hit<'a>> {
    let mut hits = Vec::new();
    let lo = st.objects.partition_point(|o| o.y < cam.y - far);
    for o in st.objects[lo..].iter().take_while(|o| o.y < cam.y + far) {
        let (px, py) = (o.x - cam.x, o.y - cam.y);
        let tc = (px * rx + py * ry) / (rlen * rlen);
        let d = (px * ry - py * rx) / rlen;
        if tc < 0.3 {
            continue;
        }
        let mut push = |r: f32, shape: Shape<'a>| {
            if d.abs() < r {
                let front = tc - (r * r - d * d).sqrt() / rlen;
                hits.push(Hit {
                    front,
                    tau: tc,
                    d: d / r,
                    shape,
                });
            }
        };
        match &o.kind {
            ObjectKind::Tree {
                trunk_h,
                canopy_r,
                canopy_z,
                tint,
                seed,
            } => {
                push(
                    0.17,
                    Shape::Trunk {
                        top: *trunk_h + canopy_r * 0.5,
                    },
                );
                push(
                    *canopy_r * 1.1,
                    Shape::Canopy {
                        zc: *canopy_z,
                        r: *canopy_r,
                        tint: *tint,
                        seed: *seed,
                    },
                );
            }
            ObjectKind::Lamp { height } => {
                push(0.09, Shape::Pole { top: *height });
                push(
                    0.32,
                    Shape::Head {
                        lo: height - 0.35,
                        hi: height - 0.05,
                    },
                );
            }
            ObjectKind::Sign {
                height,
                plate_w,
                plate_h,
                ..
            } => {
                push(
                    0.05,
                    Shape::Pole {
                        top: height + plate_h,
                    },
                );
                // The plate stands across the street (in the plane y = o.y).
                if ry.abs() > 1e-4 {
                    let tp = py / ry;
                    let fu = (cam.x + tp * rx - o.x) / plate_w;
                    if tp > 0.3 && fu.abs() < 0.5 {
                        let shape = Shape::Plate {
                            lo: *height,
                            hi: height + plate_h,
                            fu,
                            kind: &o.kind,
                        };
                        hits.push(Hit {
                            front: tp,
                            tau: tp,
                            d: 0.0,
                            shape,
                        });
                    }
                }
            }
        }
    }
    hits.sort_by(|a, b| a.front.total_cmp(&b.front));
    hits
}

/// Colour of an object at height `z` along this ray, if the ray meets it there.
pub(crate) fn shade(hit: &Hit, z: f32, cond: &Conditions) -> Option<(Rgb, bool)> {
    let lambert = 0.65 + 0.35 * (1.0 - hit.d * hit.d).max(0.0).sqrt();
    match &hit.shape {
        Shape::Trunk { top } => {
            (z >= 0.0 && z < *top).then_some((mul([0.30, 0.22, 0.15], lambert), false))
        }
        Shape::Pole { top } => {
            (z >= 0.0 && z < *top).then_some((mul([0.24, 0.25, 0.27], lambert), false))
        }
        Shape::Head { lo, hi } => (z >= *lo && z < *hi).then(|| match cond.night {
            Some(_) => ([1.0, 0.92, 0.7], true),
            None => (mul([0.2, 0.2, 0.22], lambert), false),
        }),
        Shape::Canopy {
            zc,
            r,
            tint: t,
            seed,
        } => {
            let (dx, dz) = (hit.d * r * 1.1, z - zc);
            let q = (dx * dx + dz * dz) / (r * r);
            // Lumpy crown outline, and holes where the season thinned the leaves.
            if q > 0.7 + 0.5 * value(dx * 1.3 + 17.0, z * 1.3, *seed) {
                return None;
            }
            let leaf = value(dx * 2.7, z * 2.7, seed ^ 0xA5);
            if leaf > cond.leaf_density {
                return (leaf > cond.leaf_density + 0.25 && q < 0.4)
                    .then_some((mul([0.28, 0.22, 0.16], lambert), false));
            }
            let k = (0.55 + 0.6 * value(dx * 3.1, z * 3.1, seed ^ 0x3C)) * (0.8 + 0.2 * dz / r);
            Some((mul(tint(*t, cond.foliage), k), false))
        }
        Shape::Plate { lo, hi, fu, kind } => {
            let ObjectKind::Sign {
                face, rim, round, ..
            } = kind
            else {
                return None;
            };
            if z < *lo || z >= *hi {
                return None;
            }
            let fz = (z - lo) / (hi - lo) - 0.5;
            let edge = if *round {
                let r = (fu * fu + fz * fz).sqrt();
                if r > 0.5 {
                    return None;
                }
                r > 0.38
            } else {
                fu.abs() > 0.42 || fz.abs() > 0.42
            };
            let bar = fz.abs() < 0.09 && fu.abs() < 0.28;
            Some((
                if edge {
                    *rim
                } else if bar {
                    [0.95, 0.95, 0.95]
                } else {
                    *face
                },
                false,
            ))
        }
    }
}
