//! Buildings: per-street styles (districts) and per-building façade designs.

use crate::rng::Rng;

/// Linear-ish RGB in [0, 1].
pub(crate) type Rgb = [f32; 3];

/// Street-level shop front of a building.
pub(crate) struct Shop {
    pub sign: Rgb,
    pub sign_lo: f32,
    pub sign_hi: f32,
    /// Lettering/logo blocks on the sign: (u0, u1, colour) in building coordinates.
    pub letters: Vec<(f32, f32, Rgb)>,
    pub awning: Option<(Rgb, Rgb)>,
    /// Spacing of the glass front's mullions.
    pub mullion: f32,
}

/// One building (or an alley gap) along one side of a street; `u` runs along the street.
pub(crate) struct Building {
    pub u0: f32,
    pub u1: f32,
    pub height: f32,
    pub alley: bool,
    pub base: Rgb,
    pub ground: Rgb,
    pub trim: Rgb,
    pub glass: Rgb,
    pub shutter: Option<Rgb>,
    pub ground_h: f32,
    pub floor_h: f32,
    pub floors: i32,
    pub win_dx: f32,
    pub win_off: f32,
    pub win_cols: i32,
    pub win_w: f32,
    pub win_h: f32,
    pub sill: f32,
    pub cornice: bool,
    pub pilaster_every: i32,
    pub rustic: bool,
    pub noise_amp: f32,
    pub door_u: f32,
    pub seed: u32,
    pub shop: Option<Shop>,
}

/// Plaster and brick colours of a Mediterranean city.
const FACADES: [Rgb; 14] = [
    [0.80, 0.62, 0.36],
    [0.72, 0.40, 0.26],
    [0.90, 0.85, 0.72],
    [0.70, 0.70, 0.67],
    [0.55, 0.28, 0.21],
    [0.88, 0.62, 0.50],
    [0.93, 0.83, 0.52],
    [0.62, 0.70, 0.57],
    [0.62, 0.72, 0.80],
    [0.93, 0.92, 0.89],
    [0.40, 0.40, 0.43],
    [0.52, 0.39, 0.29],
    [0.85, 0.66, 0.68],
    [0.78, 0.52, 0.30],
];
/// Saturated sign and lettering colours.
pub(crate) const SIGNS: [Rgb; 10] = [
    [0.80, 0.10, 0.10],
    [0.10, 0.25, 0.70],
    [0.10, 0.55, 0.25],
    [0.95, 0.80, 0.10],
    [0.95, 0.95, 0.95],
    [0.08, 0.08, 0.08],
    [0.95, 0.50, 0.05],
    [0.50, 0.15, 0.60],
    [0.10, 0.60, 0.70],
    [0.60, 0.05, 0.25],
];
const SHUTTERS: [Rgb; 5] = [
    [0.20, 0.40, 0.22],
    [0.45, 0.28, 0.15],
    [0.55, 0.58, 0.55],
    [0.25, 0.35, 0.55],
    [0.65, 0.30, 0.15],
];

/// A random palette entry.
pub(crate) fn pick(rng: &mut Rng, palette: &[Rgb]) -> Rgb {
    palette[rng.below(palette.len())]
}

/// A palette colour with per-channel jitter, so neighbouring buildings never match exactly.
pub(crate) fn jitter(rng: &mut Rng, c: Rgb, amount: f32) -> Rgb {
    let g = rng.range_f32(1.0 - amount, 1.0 + amount);
    c.map(|v| (v * g * rng.range_f32(1.0 - amount * 0.5, 1.0 + amount * 0.5)).clamp(0.0, 1.0))
}

/// A random palette entry, jittered.
pub(crate) fn jpick(rng: &mut Rng, palette: &[Rgb], amount: f32) -> Rgb {
    let c = pick(rng, palette);
    jitter(rng, c, amount)
}

fn scale(c: Rgb, k: f32) -> Rgb {
    c.map(|v| (v * k).clamp(0.0, 1.0))
}

/// A street's character (its district): which façade colours, how tall, how commercial.
/// Streets differ as wholes, as real districts do, not only building by building.
pub(crate) struct Style {
    palette: Vec<Rgb>,
    floors: (usize, usize),
    shops: f32,
    shutters: f32,
}

impl Style {
    pub(crate) fn new(rng: &mut Rng) -> Style {
        let n = 3 + rng.below(4);
        let palette = rng
            .sample_indices(FACADES.len(), n)
            .into_iter()
            .map(|i| FACADES[i])
            .collect();
        let low = 1 + rng.below(3);
        Style {
            palette,
            floors: (low, low + 2 + rng.below(4)),
            shops: rng.range_f32(0.2, 0.85),
            shutters: rng.range_f32(0.0, 0.7),
        }
    }
}

pub(crate) fn building(rng: &mut Rng, style: &Style, u0: f32) -> Building {
    let alley = rng.f32() < 0.1;
    let width = if alley {
        rng.range_f32(2.5, 5.0)
    } else {
        rng.range_f32(7.0, 24.0)
    };
    let base = jpick(rng, &style.palette, 0.12);
    let ground_h = rng.range_f32(3.6, 5.0);
    let floor_h = rng.range_f32(2.9, 3.8);
    let floors = (style.floors.0 + rng.below(style.floors.1 - style.floors.0 + 1)) as i32;
    let win_dx = rng.range_f32(2.2, 4.2).min(width - 0.6).max(1.0);
    let win_cols = (((width - 0.8) / win_dx).floor() as i32).max(1);
    let win_h = floor_h * rng.range_f32(0.42, 0.66);
    let shop = (!alley && rng.f32() < style.shops).then(|| {
        let sign_hi = ground_h - rng.range_f32(0.15, 0.4);
        let sign_lo = sign_hi - rng.range_f32(0.55, 1.1);
        let sign = pick(rng, &SIGNS);
        let ink = pick(rng, &SIGNS);
        let start = rng.range_f32(0.6, (width * 0.4).max(0.7));
        let mut letters = Vec::new();
        let mut u = start;
        for _ in 0..3 + rng.below(8) {
            let w = rng.range_f32(0.25, 0.7);
            if u + w > width - 0.5 {
                break;
            }
            // An occasional logo block in a third colour breaks up the lettering rhythm.
            let c = if rng.f32() < 0.2 {
                pick(rng, &SIGNS)
            } else {
                ink
            };
            letters.push((u, u + w, c));
            u += w + rng.range_f32(0.08, 0.3);
        }
        let awning = (rng.f32() < 0.45).then(|| (pick(rng, &SIGNS), pick(rng, &SIGNS)));
        Shop {
            sign,
            sign_lo,
            sign_hi,
            letters,
            awning,
            mullion: rng.range_f32(1.4, 3.2),
        }
    });
    Building {
        u0,
        u1: u0 + width,
        height: ground_h + floors as f32 * floor_h + rng.range_f32(0.3, 1.4),
        alley,
        base,
        ground: if rng.f32() < 0.4 {
            jpick(rng, &FACADES, 0.1)
        } else {
            scale(base, 0.85)
        },
        trim: if rng.f32() < 0.6 {
            jitter(rng, [0.92, 0.90, 0.84], 0.05)
        } else {
            scale(base, 0.7)
        },
        glass: jitter(rng, [0.18, 0.22, 0.27], 0.3),
        shutter: (rng.f32() < style.shutters).then(|| jpick(rng, &SHUTTERS, 0.1)),
        ground_h,
        floor_h,
        floors,
        win_dx,
        win_off: (width - win_cols as f32 * win_dx) / 2.0,
        win_cols,
        win_w: win_dx * rng.range_f32(0.32, 0.6),
        win_h,
        sill: (floor_h - win_h) * rng.range_f32(0.45, 0.7),
        cornice: rng.f32() < 0.5,
        pilaster_every: if rng.f32() < 0.3 {
            1 + rng.below(2) as i32
        } else {
            0
        },
        rustic: rng.f32() < 0.3,
        noise_amp: rng.range_f32(0.04, 0.2),
        door_u: rng.range_f32(0.3, (width - 1.6).max(0.4)),
        seed: rng.next_u64() as u32,
        shop,
    }
}
