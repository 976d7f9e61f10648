//! DINOv2's position embedding at another input size, computed once at build time exactly as
//! `DinoVisionTransformer.interpolate_pos_encoding` does it at every forward pass:
//!
//! * at the checkpoint's own grid, square input (`npatch == N and w == h`): unchanged;
//! * otherwise the `M×M` patch grid is resized by `F.interpolate(mode="bicubic",
//!   align_corners=False, antialias=False)` with `scale_factor = ((h0 + 0.1) / M,
//!   (w0 + 0.1) / M)` to `h0×w0` (`floor(M · scale)`). Given a scale factor, PyTorch maps an
//!   output index `d` to the source coordinate `(d + 0.5) / scale − 0.5` — through the scale,
//!   not `M / h0` — and uses Keys' cubic convolution with `A = −0.75` over the 4 nearest
//!   source cells, indices clamped to the grid (no clamping of the coordinate itself).
//!
//! Sums are taken in f64 and rounded once to f32 (PyTorch computes in f32; the two differ
//! by a few ulps). The class token's embedding is kept as it is.

use anyhow::{ensure, Result};

/// `interpolate_offset` of every DINOv2 hub model.
pub const OFFSET: f64 = 0.1;

/// Keys' cubic convolution parameter in PyTorch's bicubic.
pub const A: f64 = -0.75;

/// PyTorch's 4 cubic weights for the source cells `i−1, i, i+1, i+2`, at fraction `t` of the
/// way from cell `i` to `i+1` (`get_cubic_upsample_coefficients`).
pub fn cubic_weights(t: f64) -> [f64; 4] {
    let near = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let far = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)]
}

/// For each of the `out` output cells along an axis of `m` source cells, the 4 clamped
/// source indices and their weights, with PyTorch's scale-factor coordinate mapping.
fn axis_taps(m: usize, out: usize) -> Vec<([usize; 4], [f64; 4])> {
    let scale = (out as f64 + OFFSET) / m as f64;
    (0..out)
        .map(|d| {
            let real = (d as f64 + 0.5) / scale - 0.5;
            let i = real.floor();
            let w = cubic_weights(real - i);
            let idx = [-1.0, 0.0, 1.0, 2.0].map(|k| (i + k).clamp(0.0, (m - 1) as f64) as usize);
            (idx, w)
        })
        .collect()
}

/// The output side PyTorch gives for a source side `m` and an output of `out` cells:
/// `floor(m · (out + 0.1) / m)`, which must come back to `out`.
fn check_side(m: usize, out: usize) -> Result<()> {
    let scale = (out as f64 + OFFSET) / m as f64;
    let side = (m as f64 * scale).floor() as usize;
    ensure!(
        side == out,
        "the position grid {m} resized to {out} would have {side} cells"
    );
    Ok(())
}

/// The position embedding `pos` (`[1 + m·m, dim]`: the class token's, then the `m×m` grid
/// row-major) for a `gh×gw` patch grid: `[1 + gh·gw, dim]`.
pub fn resize_pos_embed(
    pos: &[f32],
    m: usize,
    dim: usize,
    (gh, gw): (usize, usize),
) -> Result<Vec<f32>> {
    ensure!(
        pos.len() == (1 + m * m) * dim && m > 0 && gh > 0 && gw > 0,
        "position embedding of {} values is not 1 + {m}×{m} tokens of {dim}",
        pos.len()
    );
    if gh == m && gw == m {
        return Ok(pos.to_vec());
    }
    check_side(m, gh)?;
    check_side(m, gw)?;
    let (rows, cols) = (axis_taps(m, gh), axis_taps(m, gw));
    let grid = &pos[dim..];
    let mut out = pos[..dim].to_vec();
    out.reserve(gh * gw * dim);
    let mut acc = vec![0f64; dim];
    for (ri, rw) in &rows {
        for (ci, cw) in &cols {
            acc.iter_mut().for_each(|a| *a = 0.0);
            for (y, wy) in ri.iter().zip(rw) {
                for (x, wx) in ci.iter().zip(cw) {
                    let w = wy * wx;
                    let src = &grid[(y * m + x) * dim..(y * m + x + 1) * dim];
                    acc.iter_mut()
                        .zip(src)
                        .for_each(|(a, &s)| *a += w * s as f64);
                }
            }
            out.extend(acc.iter().map(|&a| a as f32));
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;

    /// Keys' kernel as a function of the distance to a tap (not PyTorch's per-tap formulas).
    fn keys(x: f64) -> f64 {
        let x = x.abs();
        match x {
            x if x <= 1.0 => (A + 2.0) * x.powi(3) - (A + 3.0) * x * x + 1.0,
            x if x < 2.0 => A * x.powi(3) - 5.0 * A * x * x + 8.0 * A * x - 4.0 * A,
            _ => 0.0,
        }
    }

    /// PyTorch's `upsample_bicubic2d` with a scale factor, written out directly in f64: the
    /// value at output `(oy, ox)` of channel `c` of an `m×m` grid.
    fn direct(
        grid: &[f32],
        m: usize,
        dim: usize,
        c: usize,
        (gh, gw): (usize, usize),
        (oy, ox): (usize, usize),
    ) -> f64 {
        let src = |o: usize, out: usize| (o as f64 + 0.5) * m as f64 / (out as f64 + 0.1) - 0.5;
        let (sy, sx) = (src(oy, gh), src(ox, gw));
        let mut v = 0.0;
        for ty in sy.floor() as i64 - 1..=sy.floor() as i64 + 2 {
            for tx in sx.floor() as i64 - 1..=sx.floor() as i64 + 2 {
                let (y, x) = (
                    ty.clamp(0, m as i64 - 1) as usize,
                    tx.clamp(0, m as i64 - 1) as usize,
                );
                v += keys(sy - ty as f64)
                    * keys(sx - tx as f64)
                    * grid[(y * m + x) * dim + c] as f64;
            }
        }
        v
    }

    #[test]
    fn cubic_weights_are_pytorchs_at_hand_checked_fractions() {
        assert_eq!(cubic_weights(0.0), [0.0, 1.0, 0.0, 0.0]);
        assert_eq!(cubic_weights(0.5), [-0.09375, 0.59375, 0.59375, -0.09375]);
        for t in [0.1, 0.37, 0.9] {
            let w = cubic_weights(t);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-12);
            assert!((w[1] - keys(t)).abs() < 1e-12 && (w[3] - keys(2.0 - t)).abs() < 1e-12);
        }
    }

    #[test]
    fn resized_embedding_matches_a_direct_bicubic_and_keeps_the_class_token() {
        let mut rng = Rng::new(7);
        for (m, dim, out) in [
            (5, 3, (3, 4)),
            (37, 2, (23, 23)),
            (37, 2, (16, 40)),
            (4, 2, (9, 2)),
        ] {
            let pos: Vec<f32> = (0..(1 + m * m) * dim).map(|_| rng.normal()).collect();
            let r = resize_pos_embed(&pos, m, dim, out).unwrap();
            assert_eq!(r.len(), (1 + out.0 * out.1) * dim);
            assert_eq!(r[..dim], pos[..dim]);
            for oy in 0..out.0 {
                for ox in 0..out.1 {
                    for c in 0..dim {
                        let want = direct(&pos[dim..], m, dim, c, out, (oy, ox));
                        let got = r[dim + (oy * out.1 + ox) * dim + c] as f64;
                        assert!(
                            (got - want).abs() < 1e-5 * (1.0 + want.abs()),
                            "{m} {out:?} {oy} {ox}: {got} vs {want}"
                        );
                    }
                }
            }
        }
    }

    /// A ramp `f(i) = i` sampled at source coordinate `s` (interior: no clamping). Keys'
    /// kernel reproduces a ramp only at `A = −0.5`; at PyTorch's −0.75 it bends it a little.
    fn ramp_at(s: f64) -> f64 {
        let i = s.floor();
        (-1..=2)
            .map(|k| (i + k as f64) * keys(s - (i + k as f64)))
            .sum()
    }

    #[test]
    fn the_offset_scale_factor_sets_the_sampling_positions() {
        // Channel 0 holds the column index, channel 1 the row, so an output is the ramp at
        // its source coordinate `(d + 0.5) · 37 / (n + 0.1) − 0.5`; with `37 / n` (an output
        // size instead of a scale factor) the centre would sample 18.0 exactly.
        let m = 37;
        let mut pos = vec![0f32; 2];
        for y in 0..m {
            for x in 0..m {
                pos.extend([x as f32, y as f32]);
            }
        }
        let r = resize_pos_embed(&pos, m, 2, (23, 23)).unwrap();
        let centre = &r[2 + (11 * 23 + 11) * 2..][..2];
        let want = ramp_at(11.5 * 37.0 / 23.1 - 0.5); // source 17.9199…
        assert!(
            (want - 17.889).abs() < 1e-3 && (want - 18.0).abs() > 0.1,
            "{want}"
        );
        for v in centre {
            assert!((*v as f64 - want).abs() < 1e-5, "{centre:?} vs {want}");
        }
        // At the checkpoint's grid DINOv2 returns the embedding itself (its `npatch == N
        // and w == h` shortcut)…
        assert_eq!(resize_pos_embed(&pos, m, 2, (37, 37)).unwrap(), pos);
        // …but a 37-row grid of another width is resampled along the rows too, at scale
        // 37.1 / 37: row 18 samples source row 18.5 · 37 / 37.1 − 0.5 = 17.950…, not 18.
        let r = resize_pos_embed(&pos, m, 2, (37, 38)).unwrap();
        let row18 = r[2 + (18 * 38 + 5) * 2 + 1] as f64;
        let want = ramp_at(18.5 * 37.0 / 37.1 - 0.5);
        assert!(
            (row18 - want).abs() < 1e-5 && (row18 - 18.0).abs() > 0.01,
            "{row18} vs {want}"
        );
        assert!(resize_pos_embed(&pos[2..], m, 2, (3, 3)).is_err());
    }
}
