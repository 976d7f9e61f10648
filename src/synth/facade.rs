//! Façade texture: a procedural function of a point on a building's front (`lu` metres
//! from its left edge, `z` metres up), giving the unlit colour and whether it glows.

use super::building::{Building, Rgb};
use super::noise::{frac, hashf, ifloor, mix, mul, value, wrap};

/// What the lighting pass needs about one façade point.
pub(crate) struct Surface {
    pub colour: Rgb,
    /// Emissive (a lit window at night): not darkened by the scene light.
    pub glow: bool,
}

/// Night-time state of the windows: fraction lit and the seed choosing which.
#[derive(Clone, Copy)]
pub(crate) struct Night {
    pub lit_prob: f32,
    pub seed: u32,
}

const WARM: Rgb = [1.0, 0.82, 0.45];

fn plain(colour: Rgb) -> Surface {
    Surface {
        colour,
        glow: false,
    }
}

/// Plaster: the base colour with blotches, and finer grain only when the sample footprint
/// `fp` (metres per sample) is small enough to resolve it (a cheap prefilter).
fn plaster(b: &Building, c: Rgb, lu: f32, z: f32, fp: f32) -> Rgb {
    let mut k = 1.0 + b.noise_amp * (value(lu * 0.45, z * 0.45, b.seed) - 0.5) * 2.0;
    if fp < 0.08 {
        let fine = value(lu * 6.0, z * 6.0, b.seed ^ 0x9e37) - 0.5;
        k += fine * 0.12 * (1.0 - fp / 0.08);
    }
    mul(c, k)
}

/// A window pane at local position (`wx`, `wz`) in [0, 1]²; `id` picks curtains, closed
/// shutters and (at night) lighting per window, so each façade has its own pattern.
fn pane(b: &Building, col: i32, floor: i32, wx: f32, wz: f32, night: Option<Night>) -> Surface {
    let h = hashf(col, floor, b.seed);
    if let Some(n) = night {
        if hashf(col, floor, b.seed ^ n.seed) < n.lit_prob {
            let k = 0.75 + 0.25 * hashf(col, floor, n.seed);
            return Surface {
                colour: mul(WARM, k),
                glow: true,
            };
        }
    }
    if let Some(s) = b.shutter {
        if h < 0.2 {
            // Closed shutter with horizontal slats.
            let slat = (frac(wz * 9.0) < 0.25) as i32 as f32;
            return plain(mul(s, 1.0 - 0.25 * slat));
        }
    }
    if h > 0.75 && wz < 0.8 {
        // Drawn curtains: a pale panel in the lower part of the pane.
        return plain(mix(
            b.glass,
            [0.85, 0.82, 0.75],
            0.55 + 0.1 * (wx * 5.0).sin(),
        ));
    }
    let sheen = 0.12 * wz + 0.06 * (1.0 - (wx - 0.5).abs() * 2.0);
    plain(mix(b.glass, [0.72, 0.78, 0.85], sheen + 0.15 * h))
}

/// Returns the façade point's colour before lighting.
pub(crate) fn shade(b: &Building, lu: f32, z: f32, fp: f32, night: Option<Night>) -> Surface {
    let width = b.u1 - b.u0;
    if b.alley {
        // A narrow gap: a deep, dark recess, a little lighter towards the sky.
        let t = (z / b.height).clamp(0.0, 1.0);
        return plain(mul(b.base, 0.18 + 0.3 * t * t));
    }
    if z > b.height - 0.35 {
        return plain(mul(b.trim, 0.9));
    }
    if z < b.ground_h {
        return ground_floor(b, lu, z, fp, width, night);
    }
    let zz = z - b.ground_h;
    let floor = ifloor(zz / b.floor_h);
    let fz = zz - floor as f32 * b.floor_h;
    if b.cornice && fz < 0.16 && floor <= b.floors {
        return plain(b.trim);
    }
    if floor < b.floors {
        let uu = lu - b.win_off;
        let col = ifloor(uu / b.win_dx);
        let fu = uu - col as f32 * b.win_dx;
        if (0..b.win_cols).contains(&col) {
            if b.pilaster_every > 0 && col % b.pilaster_every == 0 && fu < 0.28 {
                return plain(mul(b.trim, 0.95));
            }
            let x0 = (b.win_dx - b.win_w) * 0.5;
            let in_rows = fz >= b.sill && fz < b.sill + b.win_h;
            if in_rows && fu >= x0 && fu < x0 + b.win_w {
                let (wx, wz) = ((fu - x0) / b.win_w, (fz - b.sill) / b.win_h);
                let frame = 0.07 / b.win_w;
                if wx < frame || wx > 1.0 - frame || !(0.05..=0.95).contains(&wz) {
                    return plain(b.trim);
                }
                return pane(b, col, floor, wx, wz, night);
            }
            if let Some(s) = b.shutter {
                let open = hashf(col, floor, b.seed) >= 0.2;
                let half = b.win_w * 0.45;
                let beside = (fu >= x0 - half && fu < x0)
                    || (fu >= x0 + b.win_w && fu < x0 + b.win_w + half);
                if open && in_rows && beside {
                    return plain(mul(s, 0.9));
                }
            }
            // Sill ledge under each window.
            if fz >= b.sill - 0.12 && fz < b.sill && fu >= x0 - 0.1 && fu < x0 + b.win_w + 0.1 {
                return plain(b.trim);
            }
        }
    }
    plain(plaster(b, b.base, lu, z, fp))
}

fn ground_floor(
    b: &Building,
    lu: f32,
    z: f32,
    fp: f32,
    width: f32,
    night: Option<Night>,
) -> Surface {
    if let Some(shop) = &b.shop {
        let inside = lu > 0.3 && lu < width - 0.3;
        if inside && z >= shop.sign_lo && z < shop.sign_hi {
            let pad = (shop.sign_hi - shop.sign_lo) * 0.2;
            if z > shop.sign_lo + pad && z < shop.sign_hi - pad {
                if let Some(&(_, _, c)) = shop.letters.iter().find(|l| lu >= l.0 && lu < l.1) {
                    return Surface {
                        colour: c,
                        glow: night.is_some(),
                    };
                }
            }
            return Surface {
                colour: shop.sign,
                glow: night.is_some(),
            };
        }
        let mut top = shop.sign_lo - 0.1;
        if let Some((c1, c2)) = shop.awning {
            if inside && z >= shop.sign_lo - 0.8 && z < shop.sign_lo {
                // Striped awning; stripes wash out to their average when unresolvable.
                let stripe = if ifloor(lu / 0.45) % 2 == 0 { c1 } else { c2 };
                let blur = (fp / 0.3).min(1.0);
                return plain(mix(stripe, mix(c1, c2, 0.5), blur));
            }
            top = shop.sign_lo - 0.8;
        }
        if inside && z > 0.35 && z < top {
            let m = wrap(lu, shop.mullion);
            if m < 0.12 {
                return plain(b.trim);
            }
            let lit = night.is_some() && hashf(b.seed as i32, 7, night.map_or(0, |n| n.seed)) < 0.7;
            if lit {
                return Surface {
                    colour: mul(WARM, 0.8),
                    glow: true,
                };
            }
            let sheen = 0.2 * (z / top) + 0.08 * value(lu * 0.8, z * 0.8, b.seed ^ 3);
            return plain(mix(mul(b.glass, 0.8), [0.6, 0.66, 0.72], sheen));
        }
        return plain(plaster(b, b.ground, lu, z, fp));
    }
    if lu >= b.door_u && lu < b.door_u + 1.3 && z < 2.4 {
        let edge = lu < b.door_u + 0.08 || lu > b.door_u + 1.22 || z > 2.32;
        return plain(if edge { b.trim } else { mul(b.ground, 0.35) });
    }
    // Ground-floor windows follow the upper columns so the façade reads as one design.
    let uu = lu - b.win_off;
    let col = ifloor(uu / b.win_dx);
    let fu = uu - col as f32 * b.win_dx;
    let x0 = (b.win_dx - b.win_w) * 0.5;
    if (0..b.win_cols).contains(&col)
        && fu >= x0
        && fu < x0 + b.win_w
        && z > 1.1
        && z < 1.1 + b.win_h.min(b.ground_h - 1.6)
    {
        // Iron bars on ground-floor windows.
        if frac((fu - x0) / 0.18) < 0.2 {
            return plain([0.12, 0.12, 0.12]);
        }
        return pane(b, col, -1, (fu - x0) / b.win_w, (z - 1.1) / b.win_h, night);
    }
    let mut c = plaster(b, b.ground, lu, z, fp);
    if b.rustic && fp < 0.06 && frac(z / 0.5) < 0.1 {
        c = mul(c, 0.75);
    }
    if z < 0.6 {
        c = mul(c, 0.8);
    }
    plain(c)
}
