//! Hash-based value noise: a pure function of coordinates and a seed (drawn from the
//! scene's [`crate::rng::Rng`]), so textures are stable under any rendering order.

/// A well-mixed 32-bit hash of a lattice point and a seed.
#[inline]
pub(crate) fn hash(x: i32, y: i32, seed: u32) -> u32 {
    let mut h = (x as u32).wrapping_mul(0x8DA6_B343)
        ^ (y as u32).wrapping_mul(0xD816_3841)
        ^ seed.wrapping_mul(0xCB1A_B31F).rotate_left(11);
    h ^= h >> 15;
    h = h.wrapping_mul(0x2C1B_3C6D);
    h ^= h >> 12;
    h = h.wrapping_mul(0x297A_2D39);
    h ^ (h >> 15)
}

/// [`hash`] mapped to [0, 1).
#[inline]
pub(crate) fn hashf(x: i32, y: i32, seed: u32) -> f32 {
    (hash(x, y, seed) >> 8) as f32 / 16_777_216.0
}

/// `x.floor()` as an integer, without a libm call (the default x86-64 target has no
/// rounding instruction); saturates far outside the i32 range like `as` does.
#[inline]
pub(crate) fn ifloor(x: f32) -> i32 {
    let i = x as i32;
    i - ((x < i as f32) as i32)
}

/// Fractional part towards −∞ (`x - floor(x)`), in [0, 1).
#[inline]
pub(crate) fn frac(x: f32) -> f32 {
    x - ifloor(x) as f32
}

/// `x` modulo `period`, in [0, period).
#[inline]
pub(crate) fn wrap(x: f32, period: f32) -> f32 {
    frac(x / period) * period
}

/// Smoothly interpolated lattice noise in [0, 1) with unit feature size.
#[inline]
pub(crate) fn value(x: f32, y: f32, seed: u32) -> f32 {
    let (ix, iy) = (ifloor(x), ifloor(y));
    let (tx, ty) = (x - ix as f32, y - iy as f32);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let a = hashf(ix, iy, seed);
    let b = hashf(ix + 1, iy, seed);
    let c = hashf(ix, iy + 1, seed);
    let d = hashf(ix + 1, iy + 1, seed);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// Two octaves of [`value`], still in [0, 1).
#[inline]
pub(crate) fn fbm(x: f32, y: f32, seed: u32) -> f32 {
    (value(x, y, seed) * 2.0 + value(x * 2.03 + 7.1, y * 2.03 + 3.7, seed ^ 0x5bd1)) / 3.0
}

/// `c * k`, channel-wise.
#[inline]
pub(crate) fn mul(c: [f32; 3], k: f32) -> [f32; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

/// Channel-wise sum.
#[inline]
pub(crate) fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

/// Linear interpolation from `a` (t = 0) to `b` (t = 1).
#[inline]
pub(crate) fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

/// Channel-wise product.
#[inline]
pub(crate) fn tint(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] * b[0], a[1] * b[1], a[2] * b[2]]
}
