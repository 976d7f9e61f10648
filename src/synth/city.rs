//! The city layout: straight streets lined with buildings and street furniture, and the
//! places along them. Everything is drawn from the seed, street by street, so a street's
//! content does not depend on how many streets come before it.

use super::building::{building, jitter, jpick, pick, Building, Rgb, Style, SIGNS};
use crate::dataset::utm::Utm;
use crate::rng::Rng;

/// Distance between consecutive places along a street, in metres.
pub(crate) const PLACE_SPACING: f32 = 10.0;
/// Façades continue this far past both street ends, so long views never run out of city.
pub(crate) const MARGIN: f32 = 170.0;
/// The city's UTM zone (33T: central Italy).
pub(crate) const ZONE: u8 = 33;
/// Band letter of [`ZONE`] at the city's latitude.
pub(crate) const LETTER: char = 'T';
/// South-west corner of the street grid (near Rome, ~41.90°N 12.49°E).
const ORIGIN: (f64, f64) = (290_500.0, 4_641_000.0);
/// Streets are laid out in rows this far apart (so no two streets share positives).
const ROW_SPACING: f64 = 110.0;
/// Along a row, consecutive streets are separated by at least this gap.
const STREET_GAP: f64 = 80.0;
/// A row is full once it is this long.
const ROW_LENGTH: f64 = 1600.0;

/// Street furniture standing on a sidewalk.
pub(crate) enum ObjectKind {
    Tree {
        trunk_h: f32,
        canopy_r: f32,
        canopy_z: f32,
        tint: Rgb,
        seed: u32,
    },
    Lamp {
        height: f32,
    },
    Sign {
        height: f32,
        plate_w: f32,
        plate_h: f32,
        face: Rgb,
        rim: Rgb,
        round: bool,
    },
}

/// An object at street coordinates (`x` across, `y` along).
pub(crate) struct Object {
    pub x: f32,
    pub y: f32,
    pub kind: ObjectKind,
}

/// A straight street: local `y` runs along it from 0 to `length`, `x` across (right > 0).
pub(crate) struct Street {
    pub origin: (f64, f64),
    pub length: f32,
    pub half_width: f32,
    pub sidewalk: f32,
    pub road: Rgb,
    pub pavement: Rgb,
    pub cam_x: f32,
    pub cam_h: f32,
    pub cam_yaw: f32,
    /// Buildings on the left (x < 0) and right (x > 0), sorted by `u0`, contiguous.
    pub sides: [Vec<Building>; 2],
    /// Sorted by `y`.
    pub objects: Vec<Object>,
    pub seed: u32,
}

/// A database place: a position along a street.
pub(crate) struct Place {
    pub street: usize,
    pub s: f32,
}

/// The whole generated city.
pub(crate) struct City {
    pub streets: Vec<Street>,
    /// Query-visited places first, then distractor places.
    pub places: Vec<Place>,
}

fn objects(rng: &mut Rng, length: f32, half_width: f32, sidewalk: f32) -> Vec<Object> {
    let (lo, hi) = (-MARGIN, length + MARGIN);
    let curb = half_width - sidewalk * rng.range_f32(0.25, 0.45);
    let mut out = Vec::new();
    for side in [-1.0f32, 1.0] {
        // Tree-lined sides get a regular row of trees, with gaps and varied crowns.
        if rng.f32() < 0.55 {
            let spacing = rng.range_f32(7.0, 13.0);
            let tint = jitter(rng, [0.22, 0.42, 0.16], 0.2);
            let mut y = lo + rng.range_f32(0.0, spacing);
            while y < hi {
                if rng.f32() > 0.12 {
                    let canopy_r = rng.range_f32(1.4, 2.8);
                    let kind = ObjectKind::Tree {
                        trunk_h: rng.range_f32(2.0, 3.2),
                        canopy_r,
                        canopy_z: rng.range_f32(3.2, 5.5) + canopy_r * 0.5,
                        tint: jitter(rng, tint, 0.12),
                        seed: rng.next_u64() as u32,
                    };
                    out.push(Object {
                        x: side * curb,
                        y: y + rng.normal() * 0.4,
                        kind,
                    });
                }
                y += spacing;
            }
        }
        let lamp_spacing = rng.range_f32(18.0, 36.0);
        let mut y = lo + rng.range_f32(0.0, lamp_spacing);
        while y < hi {
            let kind = ObjectKind::Lamp {
                height: rng.range_f32(4.5, 7.5),
            };
            out.push(Object {
                x: side * (curb + 0.3),
                y,
                kind,
            });
            y += lamp_spacing;
        }
        let mut y = lo + rng.range_f32(5.0, 60.0);
        while y < hi {
            let kind = ObjectKind::Sign {
                height: rng.range_f32(2.2, 3.4),
                plate_w: rng.range_f32(0.5, 1.2),
                plate_h: rng.range_f32(0.5, 1.0),
                face: pick(rng, &SIGNS),
                rim: pick(rng, &SIGNS),
                round: rng.f32() < 0.5,
            };
            out.push(Object {
                x: side * (curb - 0.2),
                y,
                kind,
            });
            y += rng.range_f32(15.0, 70.0);
        }
    }
    out.sort_by(|a, b| a.y.total_cmp(&b.y));
    out
}

fn street(seed: u64, index: usize, places: usize, origin: (f64, f64)) -> Street {
    let mut rng = Rng::derive(seed, (1 << 48) | index as u64);
    let length = places as f32 * PLACE_SPACING;
    let half_width = rng.range_f32(6.0, 11.0);
    let sidewalk = rng.range_f32(1.8, 3.5).min(half_width * 0.35);
    let style = Style::new(&mut rng);
    let sides = [0, 1].map(|_| {
        let mut v = Vec::new();
        let mut u = -MARGIN - rng.range_f32(0.0, 10.0);
        while u < length + MARGIN {
            let b = building(&mut rng, &style, u);
            u = b.u1;
            v.push(b);
        }
        v
    });
    let objects = objects(&mut rng, length, half_width, sidewalk);
    // Half the streets are filmed looking along the street, half obliquely at one side.
    let cam_yaw = if rng.f32() < 0.5 {
        if rng.f32() < 0.5 {
            0.0
        } else {
            std::f32::consts::PI
        }
    } else {
        let a = rng.range_f32(30.0, 55.0).to_radians();
        let side = if rng.f32() < 0.5 { -1.0 } else { 1.0 };
        if rng.f32() < 0.5 {
            side * a
        } else {
            std::f32::consts::PI - side * a
        }
    };
    let lane = half_width - sidewalk;
    Street {
        origin,
        length,
        half_width,
        sidewalk,
        road: jitter(&mut rng, [0.32, 0.32, 0.34], 0.15),
        pavement: jpick(
            &mut rng,
            &[[0.62, 0.60, 0.56], [0.55, 0.50, 0.45], [0.70, 0.68, 0.66]],
            0.08,
        ),
        cam_x: rng.range_f32(-0.4, 0.4) * lane,
        cam_h: rng.range_f32(2.0, 2.6),
        cam_yaw,
        sides,
        objects,
        seed: rng.next_u64() as u32,
    }
}

/// Splits `total` places into street lengths of 12..=40 places.
fn street_lengths(rng: &mut Rng, total: usize) -> Vec<usize> {
    let mut out = Vec::new();
    let mut left = total;
    while left > 0 {
        let n = (12 + rng.below(29)).min(left);
        out.push(n);
        left -= n;
    }
    out
}

impl City {
    /// Lays out `visited` query-visited places and `distractors` database-only places, with
    /// the street grid `north_offset` metres north of the city's origin.
    pub(crate) fn new(seed: u64, visited: usize, distractors: usize, north_offset: f64) -> City {
        let mut rng = Rng::derive(seed, 1 << 40);
        let mut lengths: Vec<(usize, bool)> = street_lengths(&mut rng, visited)
            .into_iter()
            .map(|n| (n, true))
            .collect();
        lengths.extend(
            street_lengths(&mut rng, distractors)
                .into_iter()
                .map(|n| (n, false)),
        );
        // Interleave visited and distractor streets on the grid so neither clusters.
        let mut order: Vec<usize> = (0..lengths.len()).collect();
        rng.shuffle(&mut order);
        let mut origins = vec![(0.0, 0.0); lengths.len()];
        let (mut east, mut row) = (0.0f64, 0.0f64);
        for &i in &order {
            let len = lengths[i].0 as f64 * f64::from(PLACE_SPACING);
            if east > 0.0 && east + len > ROW_LENGTH {
                east = 0.0;
                row += 1.0;
            }
            origins[i] = (ORIGIN.0 + east, ORIGIN.1 + north_offset + row * ROW_SPACING);
            east += len + STREET_GAP;
        }
        let mut streets = Vec::with_capacity(lengths.len());
        let mut visited_places = Vec::new();
        let mut distractor_places = Vec::new();
        for (i, &(n, is_visited)) in lengths.iter().enumerate() {
            streets.push(street(seed, i, n, origins[i]));
            let target = if is_visited {
                &mut visited_places
            } else {
                &mut distractor_places
            };
            target.extend((0..n).map(|k| Place {
                street: i,
                s: (k as f32 + 0.5) * PLACE_SPACING,
            }));
        }
        visited_places.extend(distractor_places);
        City {
            streets,
            places: visited_places,
        }
    }

    /// UTM position of street coordinates (`x` across, `y` along); streets run east, with
    /// +x (the right-hand side) to the south.
    pub(crate) fn utm(&self, street: usize, x: f32, y: f32) -> Utm {
        let st = &self.streets[street];
        Utm {
            easting: st.origin.0 + f64::from(y),
            northing: st.origin.1 - f64::from(x),
            zone: ZONE,
            letter: LETTER,
        }
    }
}
