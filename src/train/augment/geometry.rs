//! The geometric transforms as torchvision defines them on tensors: horizontal flip, crop,
//! rotation (`F.rotate`: an inverse affine grid, nearest sampling) and perspective
//! (`F.perspective`: the 8 coefficients that map the end corners back to the start ones,
//! bilinear sampling). Both grids sample pixel centres (`align_corners=False`) and fill
//! with 0 outside the image.

use super::Picture;

/// Mirrors left and right.
pub fn hflip(p: &mut Picture) {
    let w = p.width;
    for row in p.data.chunks_mut(3 * w) {
        for x in 0..w / 2 {
            for c in 0..3 {
                row.swap(3 * x + c, 3 * (w - 1 - x) + c);
            }
        }
    }
}

/// The `h × w` window at row `top`, column `left`.
pub fn crop(p: &Picture, top: usize, left: usize, h: usize, w: usize) -> Picture {
    let mut data = Vec::with_capacity(3 * h * w);
    for y in top..top + h {
        let start = 3 * (y * p.width + left);
        data.extend_from_slice(&p.data[start..start + 3 * w]);
    }
    Picture {
        width: w,
        height: h,
        data,
    }
}

/// Rotated by `degrees` counter-clockwise about the centre, same size, nearest sampling.
pub fn rotate(p: &Picture, degrees: f32) -> Picture {
    // torchvision's inverse matrix for angle −degrees, no shear, translation or scale, on
    // coordinates centred on the image.
    let rot = f64::from(-degrees).to_radians();
    let (cos, sin) = (rot.cos() as f32, rot.sin() as f32);
    let m = [cos, sin, 0.0, -sin, cos, 0.0];
    let (w, h) = (p.width as f32, p.height as f32);
    sample(p, |x, y| {
        let (xc, yc) = (x + 0.5 - 0.5 * w, y + 0.5 - 0.5 * h);
        let sx = m[0] * xc + m[1] * yc + m[2];
        let sy = m[3] * xc + m[4] * yc + m[5];
        // grid_sample's pixel coordinate, rounded half to even as nearbyint does.
        let (px, py) = (
            (sx + 0.5 * w - 0.5).round_ties_even(),
            (sy + 0.5 * h - 0.5).round_ties_even(),
        );
        nearest(p, px, py)
    })
}

/// Warped so that the corners `start` (top-left, top-right, bottom-right, bottom-left, as
/// `[x, y]`) land on `end`, bilinear sampling.
pub fn perspective(p: &Picture, start: [[f64; 2]; 4], end: [[f64; 2]; 4]) -> Picture {
    let c = perspective_coeffs(start, end).map(|v| v as f32);
    sample(p, |x, y| {
        let (xo, yo) = (x + 0.5, y + 0.5);
        let den = c[6] * xo + c[7] * yo + 1.0;
        let sx = (c[0] * xo + c[1] * yo + c[2]) / den - 0.5;
        let sy = (c[3] * xo + c[4] * yo + c[5]) / den - 0.5;
        // torchvision samples a ones channel alongside and multiplies by it (fill 0), so
        // pixels near the border are weighted by how much of their footprint is inside.
        let (v, inside) = bilinear(p, sx, sy);
        v.map(|c| c * inside)
    })
}

/// `_get_perspective_coeffs`: the least-squares (here exact, 8 equations) solution of the
/// homography taking `end` to `start`.
pub fn perspective_coeffs(start: [[f64; 2]; 4], end: [[f64; 2]; 4]) -> [f64; 8] {
    let mut a = [[0f64; 9]; 8];
    for (i, (e, s)) in end.iter().zip(&start).enumerate() {
        a[2 * i] = [
            e[0],
            e[1],
            1.0,
            0.0,
            0.0,
            0.0,
            -s[0] * e[0],
            -s[0] * e[1],
            s[0],
        ];
        a[2 * i + 1] = [
            0.0,
            0.0,
            0.0,
            e[0],
            e[1],
            1.0,
            -s[1] * e[0],
            -s[1] * e[1],
            s[1],
        ];
    }
    // Gaussian elimination with partial pivoting on the augmented matrix.
    for col in 0..8 {
        let pivot = (col..8)
            .max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))
            .unwrap_or(col);
        a.swap(col, pivot);
        let d = a[col][col];
        if d.abs() < 1e-12 {
            continue;
        }
        let pivot_row = a[col];
        for (r, row) in a.iter_mut().enumerate() {
            if r != col {
                let f = row[col] / d;
                for (v, p) in row[col..].iter_mut().zip(&pivot_row[col..]) {
                    *v -= f * p;
                }
            }
        }
    }
    std::array::from_fn(|i| {
        if a[i][i].abs() < 1e-12 {
            0.0
        } else {
            a[i][8] / a[i][i]
        }
    })
}

/// A picture of `p`'s size whose pixel `(x, y)` is `f(x, y)`.
fn sample(p: &Picture, f: impl Fn(f32, f32) -> [f32; 3]) -> Picture {
    let mut data = Vec::with_capacity(p.data.len());
    for y in 0..p.height {
        for x in 0..p.width {
            data.extend_from_slice(&f(x as f32, y as f32));
        }
    }
    Picture {
        width: p.width,
        height: p.height,
        data,
    }
}

fn pixel(p: &Picture, x: i64, y: i64) -> Option<[f32; 3]> {
    let inside = x >= 0 && y >= 0 && (x as usize) < p.width && (y as usize) < p.height;
    inside.then(|| {
        let i = 3 * (y as usize * p.width + x as usize);
        [p.data[i], p.data[i + 1], p.data[i + 2]]
    })
}

fn nearest(p: &Picture, x: f32, y: f32) -> [f32; 3] {
    pixel(p, x as i64, y as i64).unwrap_or([0.0; 3])
}

/// Bilinear sample at pixel coordinates `(x, y)` with zeros outside, and the same sample of
/// an all-ones image (the share of the footprint inside).
fn bilinear(p: &Picture, x: f32, y: f32) -> ([f32; 3], f32) {
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (mut v, mut inside) = ([0f32; 3], 0f32);
    for (dy, wy) in [(0, 1.0 - fy), (1, fy)] {
        for (dx, wx) in [(0, 1.0 - fx), (1, fx)] {
            if let Some(px) = pixel(p, x0 as i64 + dx, y0 as i64 + dy) {
                let wgt = wx * wy;
                inside += wgt;
                for c in 0..3 {
                    v[c] += wgt * px[c];
                }
            }
        }
    }
    (v, inside)
}
