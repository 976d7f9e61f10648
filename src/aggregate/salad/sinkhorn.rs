//! SALAD's optimal-transport assignment (after OpenGlue, as `serizba/salad`'s
//! `get_matching_probs`): the m×n score matrix with a dust-bin row of score `z` appended,
//! log-space Sinkhorn iterations towards the marginals `a = 1/(n+m)` for each cluster and
//! `(n−m)/(n+m)` for the dust bin, `b = 1/(n+m)` for each location, and the transport plan
//! rescaled by `n+m`; the dust-bin row is dropped.

use anyhow::{ensure, Result};

/// SALAD's iteration count.
pub const ITERATIONS: usize = 3;

/// `log Σ exp(x)` of one row, as torch computes it (the maximum taken out first).
fn log_sum_exp(xs: impl Iterator<Item = f32> + Clone) -> f32 {
    let top = xs.clone().fold(f32::NEG_INFINITY, f32::max);
    if !top.is_finite() {
        return top;
    }
    top + xs.map(|x| (x - top).exp()).sum::<f32>().ln()
}

/// The assignment (m×n, row-major) of `n` locations to `m` clusters from the scores `s`
/// (m×n) and the dust-bin score `z`; refuses `n ≤ m` (the dust bin's mass `n − m`).
pub fn matching_probs(s: &[f32], m: usize, n: usize, z: f32) -> Result<Vec<f32>> {
    ensure!(
        n > m,
        "SALAD needs more locations than clusters: the map has {n}, the head {m} clusters \
         (use a larger input or fewer --clusters)"
    );
    let rows = m + 1;
    let at = |i: usize, j: usize| if i < m { s[i * n + j] } else { z };
    let norm = -((n + m) as f32).ln();
    let log_a = |i: usize| {
        if i < m {
            norm
        } else {
            norm + ((n - m) as f32).ln()
        }
    };
    let (mut u, mut v) = (vec![0.0f32; rows], vec![0.0f32; n]);
    for _ in 0..ITERATIONS {
        for (i, ui) in u.iter_mut().enumerate() {
            *ui = log_a(i) - log_sum_exp((0..n).map(|j| at(i, j) + v[j]));
        }
        for (j, vj) in v.iter_mut().enumerate() {
            *vj = norm - log_sum_exp((0..rows).map(|i| at(i, j) + u[i]));
        }
    }
    let mut p = Vec::with_capacity(m * n);
    for (i, ui) in u.iter().take(m).enumerate() {
        p.extend((0..n).map(|j| (at(i, j) + ui + v[j] - norm).exp()));
    }
    Ok(p)
}

/// The same for a batch of scores `s` (B×m×n) and the one-element `z`: B×m×n.
#[cfg(feature = "train")]
pub fn matching_probs_graph(
    s: &candle_core::Tensor,
    z: &candle_core::Tensor,
) -> Result<candle_core::Tensor> {
    use candle_core::{Device, Tensor};
    let (b, m, n) = s.dims3()?;
    ensure!(
        n > m,
        "SALAD needs more locations than clusters: the maps have {n}, the head {m} clusters"
    );
    let lse = |x: &Tensor, dim: usize| -> candle_core::Result<Tensor> {
        // The maximum held constant: the gradient is the softmax either way.
        let top = x.max_keepdim(dim)?.detach();
        (x.broadcast_sub(&top)?.exp()?.sum_keepdim(dim)?.log()? + top)?.squeeze(dim)
    };
    let dust = z.reshape((1, 1, 1))?.broadcast_as((b, 1, n))?;
    let scores = Tensor::cat(&[s, &dust.contiguous()?], 1)?;
    let norm = -((n + m) as f64).ln();
    let mut a = vec![norm as f32; m + 1];
    a[m] += ((n - m) as f32).ln();
    let log_a = Tensor::from_vec(a, (1, m + 1), &Device::Cpu)?;
    let mut u = Tensor::zeros((b, m + 1), candle_core::DType::F32, &Device::Cpu)?;
    let mut v = Tensor::zeros((b, n), candle_core::DType::F32, &Device::Cpu)?;
    for _ in 0..ITERATIONS {
        u = log_a.broadcast_sub(&lse(&scores.broadcast_add(&v.unsqueeze(1)?)?, 2)?)?;
        v = lse(&scores.broadcast_add(&u.unsqueeze(2)?)?, 1)?
            .neg()?
            .affine(1.0, norm)?;
    }
    let log_p = scores
        .broadcast_add(&u.unsqueeze(2)?)?
        .broadcast_add(&v.unsqueeze(1)?)?
        .affine(1.0, -norm)?;
    Ok(log_p.exp()?.narrow(1, 0, m)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plan_keeps_its_marginals_and_refuses_too_few_locations() {
        // After the last column update each location's mass over the clusters and the dust
        // bin is exactly 1 (b = 1/(n+m), rescaled by n+m); without the dust bin, below 1.
        let (m, n) = (2, 5);
        let s: Vec<f32> = (0..m * n).map(|i| (i as f32 * 0.7).sin()).collect();
        let p = matching_probs(&s, m, n, 1.0).unwrap();
        assert_eq!(p.len(), m * n);
        for j in 0..n {
            let column = p[j] + p[n + j];
            assert!(column > 0.0 && column < 1.0, "location {j}: {column}");
        }
        let e = matching_probs(&s[..4], 2, 2, 1.0).unwrap_err().to_string();
        assert!(
            e.contains("more locations than clusters: the map has 2"),
            "{e}"
        );
    }
}
