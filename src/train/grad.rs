//! Hand-written backward passes of the trainable heads, through the same forward code the
//! index and query path run ([`NetVlad::forward_traced`], [`pooling::gem_traced`]).
//!
//! Parameters are handled as one flat vector per head ([`params`] / [`set_params`]):
//! NetVLAD `[assignment (K×C), centroids (K×C)]`, GeM `[p, fc.weight, fc.bias]`.

use anyhow::{bail, ensure, Result};
use faer::MatRef;

use crate::aggregate::netvlad::VladTrace;
use crate::aggregate::pooling::{self, GemTrace, GEM_EPS};
use crate::aggregate::{matmul, matmul_abt, Aggregator, L2Mode, NetVlad};
use crate::model::FeatureMap;

/// What a head's forward pass kept for its backward pass.
pub enum Trace<'a> {
    /// NetVLAD.
    Vlad(VladTrace),
    /// GeM (+FC).
    Gem(GemTrace<'a>),
}

impl Trace<'_> {
    /// The descriptor.
    pub fn out(&self) -> &[f32] {
        match self {
            Trace::Vlad(t) => &t.out,
            Trace::Gem(t) => &t.out,
        }
    }
}

/// Refuses a head that cannot be trained (only NetVLAD and GeM have parameters).
pub fn check_trainable(head: &Aggregator) -> Result<()> {
    match head {
        Aggregator::Netvlad(_) | Aggregator::Gem { .. } => Ok(()),
        other => bail!(
            "{} has no parameters to train: train netvlad or gem",
            other.name()
        ),
    }
}

/// The head's forward pass on `map`, keeping what [`backward`] needs.
pub fn forward<'a>(head: &Aggregator, map: &'a FeatureMap) -> Result<Trace<'a>> {
    crate::aggregate::check_map(map)?;
    Ok(match head {
        Aggregator::Netvlad(v) => Trace::Vlad(v.forward_traced(map)?),
        Aggregator::Gem { p, l2, fc } => {
            if let Some(fc) = fc {
                fc.check(map.channels)?;
            }
            Trace::Gem(pooling::gem_traced(map, *p, *l2, fc.as_ref()))
        }
        other => bail!("{} cannot be trained", other.name()),
    })
}

/// The head's parameters as one vector.
pub fn params(head: &Aggregator) -> Vec<f32> {
    match head {
        Aggregator::Netvlad(v) => [v.assignment.as_slice(), &v.centroids].concat(),
        Aggregator::Gem { p, fc, .. } => {
            let mut out = vec![*p];
            if let Some(fc) = fc {
                out.extend(&fc.weight);
                out.extend(&fc.bias);
            }
            out
        }
        _ => Vec::new(),
    }
}

/// Writes `values` (laid out as [`params`]) back into the head.
pub fn set_params(head: &mut Aggregator, values: &[f32]) -> Result<()> {
    ensure!(
        values.len() == params(head).len(),
        "{} parameters given for a head of {}",
        values.len(),
        params(head).len()
    );
    match head {
        Aggregator::Netvlad(v) => {
            let n = v.assignment.len();
            v.assignment.copy_from_slice(&values[..n]);
            v.centroids.copy_from_slice(&values[n..]);
        }
        Aggregator::Gem { p, fc, .. } => {
            *p = values[0];
            if let Some(fc) = fc {
                let n = fc.weight.len();
                fc.weight.copy_from_slice(&values[1..1 + n]);
                fc.bias.copy_from_slice(&values[1 + n..]);
            }
        }
        _ => {}
    }
    Ok(())
}

/// Backward of `y = u / n` (n = max(‖u‖, ε) as computed forward): `(g − y (y·g)) / n`.
fn l2_backward(y: &[f32], n: f32, g: &[f32]) -> Vec<f32> {
    let dot: f32 = y.iter().zip(g).map(|(a, b)| a * b).sum();
    y.iter()
        .zip(g)
        .map(|(yi, gi)| (gi - yi * dot) / n)
        .collect()
}

/// Adds to `grad` (laid out as [`params`]) the gradient of a loss whose gradient with
/// respect to the descriptor of `trace` is `g_out`.
pub fn backward(head: &Aggregator, trace: &Trace, g_out: &[f32], grad: &mut [f32]) {
    match (head, trace) {
        (Aggregator::Netvlad(v), Trace::Vlad(t)) => vlad_backward(v, t, g_out, grad),
        (Aggregator::Gem { p, l2, fc }, Trace::Gem(t)) => {
            let g_pre = l2_backward(&t.out, t.norm, g_out);
            let g_pooled = match fc {
                Some(fc) => {
                    let (w, rest) = grad[1..].split_at_mut(fc.weight.len());
                    for ((row, go), gb) in w.chunks_exact_mut(fc.in_dim).zip(&g_pre).zip(rest) {
                        row.iter_mut()
                            .zip(&t.fc_in)
                            .for_each(|(gw, q)| *gw += go * q);
                        *gb += go;
                    }
                    let mut gq = vec![0.0f32; fc.in_dim];
                    for (row, go) in fc.weight.chunks_exact(fc.in_dim).zip(&g_pre) {
                        gq.iter_mut().zip(row).for_each(|(g, w)| *g += go * w);
                    }
                    if *l2 == L2Mode::AfterPool {
                        let n = t.pooled.iter().map(|v| v * v).sum::<f32>().sqrt();
                        l2_backward(&t.fc_in, n.max(crate::aggregate::NORM_EPS), &gq)
                    } else {
                        gq
                    }
                }
                None => g_pre,
            };
            grad[0] += gem_p_gradient(t, *p, &g_pooled);
        }
        _ => debug_assert!(false, "trace of another head"),
    }
}

/// `Σ_c g_c ∂y_c/∂p` for `y_c = M_c^(1/p)`, `M_c = mean(z^p)`:
/// `∂y/∂p = y (M'/(p M) − ln M / p²)` with `M' = mean(z^p ln z)`.
fn gem_p_gradient(t: &GemTrace, p: f32, g_pooled: &[f32]) -> f32 {
    let hw = t.input.len() / t.pooled.len().max(1);
    let p = f64::from(p);
    let mut total = 0.0f64;
    for (c, plane) in t.input.chunks_exact(hw).enumerate() {
        let m = t.mean_pow[c];
        if m <= 0.0 {
            continue;
        }
        let m_prime = plane
            .iter()
            .map(|&v| {
                let z = f64::from(v.max(GEM_EPS));
                z.powf(p) * z.ln()
            })
            .sum::<f64>()
            / hw as f64;
        let y = f64::from(t.pooled[c]);
        total += f64::from(g_pooled[c]) * y * (m_prime / (p * m) - m.ln() / (p * p));
    }
    total as f32
}

fn vlad_backward(v: &NetVlad, t: &VladTrace, g_out: &[f32], grad: &mut [f32]) {
    let (k, c) = (v.clusters, v.channels);
    let l = t.locals.len() / c;
    let g_u = l2_backward(&t.out, t.total_norm, g_out);
    // Through each cluster's intra-normalisation.
    let mut g_v = vec![0.0f32; k * c];
    for j in 0..k {
        let r = j * c..(j + 1) * c;
        let gv = l2_backward(&t.intra[r.clone()], t.intra_norms[j], &g_u[r.clone()]);
        g_v[r].copy_from_slice(&gv);
    }
    // V_k = Σ_l a_lk x̂_l − m_k c_k: ∂/∂c_k = −m_k g_v_k; ∂/∂a_lk = g_v_k·x̂_l − g_v_k·c_k.
    let mut mass = vec![0.0f32; k];
    for row in t.assign.chunks_exact(k) {
        mass.iter_mut().zip(row).for_each(|(m, a)| *m += a);
    }
    let (g_w, g_c) = grad.split_at_mut(k * c);
    let gv_dot_c: Vec<f32> = g_v
        .chunks_exact(c)
        .zip(v.centroids.chunks_exact(c))
        .map(|(g, ck)| g.iter().zip(ck).map(|(a, b)| a * b).sum())
        .collect();
    for ((gc, gv), m) in g_c.chunks_exact_mut(c).zip(g_v.chunks_exact(c)).zip(&mass) {
        gc.iter_mut().zip(gv).for_each(|(a, b)| *a -= m * b);
    }
    let mut g_a = matmul_abt(&t.locals, l, c, &g_v, k);
    // Softmax over clusters: ∂s_lk = a_lk (∂a_lk − Σ_j a_lj ∂a_lj); logits s = x̂ Wᵀ.
    for (ga, a) in g_a.chunks_exact_mut(k).zip(t.assign.chunks_exact(k)) {
        ga.iter_mut().zip(&gv_dot_c).for_each(|(g, d)| *g -= d);
        let s: f32 = ga.iter().zip(a).map(|(g, a)| g * a).sum();
        ga.iter_mut().zip(a).for_each(|(g, a)| *g = a * (*g - s));
    }
    let gw = matmul(
        MatRef::from_row_major_slice(&g_a, l, k).transpose(),
        MatRef::from_row_major_slice(&t.locals, l, c),
    );
    g_w.iter_mut().zip(&gw).for_each(|(a, b)| *a += b);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::aggregate::{AggregatorKind, AggregatorSpec, Linear};
    use crate::rng::Rng;

    fn random_map(c: usize, h: usize, w: usize, seed: u64) -> FeatureMap {
        let mut rng = Rng::new(seed);
        let data = (0..c * h * w).map(|_| rng.range_f32(-1.0, 1.0)).collect();
        FeatureMap::new(c, h, w, data).unwrap()
    }

    /// A scalar of the descriptor with a known gradient: `Σ_i r_i d_i`.
    fn loss(head: &Aggregator, map: &FeatureMap, r: &[f32]) -> f64 {
        let t = forward(head, map).unwrap();
        t.out()
            .iter()
            .zip(r)
            .map(|(a, b)| f64::from(*a) * f64::from(*b))
            .sum()
    }

    /// Central finite differences against the analytic gradient on every parameter.
    fn check(head: &Aggregator, map: &FeatureMap, h: f32, tol: f64) {
        let dim = forward(head, map).unwrap().out().len();
        let mut rng = Rng::new(5);
        let r: Vec<f32> = (0..dim).map(|_| rng.range_f32(-1.0, 1.0)).collect();
        let base = params(head);
        let mut grad = vec![0.0; base.len()];
        backward(head, &forward(head, map).unwrap(), &r, &mut grad);
        let scale = grad.iter().fold(0.0f64, |m, g| m.max(f64::from(g.abs())));
        assert!(scale > 0.0, "zero gradient");
        for i in 0..base.len() {
            let at = |d: f32| {
                let mut hd = head.clone();
                let mut p = base.clone();
                p[i] += d;
                set_params(&mut hd, &p).unwrap();
                loss(&hd, map, &r)
            };
            let fd = (at(h) - at(-h)) / (2.0 * f64::from(h));
            let err = (fd - f64::from(grad[i])).abs();
            assert!(
                err <= tol * scale,
                "{} parameter {i}: finite difference {fd} vs analytic {}",
                head.name(),
                grad[i]
            );
        }
    }

    #[test]
    fn netvlad_gradient_matches_finite_differences() {
        let maps: Vec<_> = (0..4).map(|s| random_map(6, 3, 4, s)).collect();
        let spec = AggregatorSpec {
            kind: AggregatorKind::Netvlad,
            clusters: 3,
            sample_size: 48,
            ..Default::default()
        };
        let head = spec.build(&maps).unwrap();
        check(&head, &random_map(6, 2, 3, 9), 1e-2, 2e-2);
    }

    #[test]
    fn gem_and_gem_fc_gradients_match_finite_differences() {
        let map = FeatureMap {
            data: random_map(5, 3, 3, 2)
                .data
                .iter()
                .map(|v| v.abs() + 0.05)
                .collect(),
            ..random_map(5, 3, 3, 2)
        };
        for l2 in [L2Mode::BeforePool, L2Mode::AfterPool, L2Mode::None] {
            let plain = Aggregator::Gem {
                p: 2.5,
                l2,
                fc: None,
            };
            check(&plain, &map, 1e-2, 2e-2);
            let fc = Aggregator::Gem {
                p: 3.0,
                l2,
                fc: Some(Linear::init(5, 4, 3).unwrap()),
            };
            check(&fc, &map, 1e-2, 2e-2);
        }
    }

    #[test]
    fn params_round_trip_and_untrainable_heads_are_refused() {
        let mut head = Aggregator::Gem {
            p: 3.0,
            l2: L2Mode::BeforePool,
            fc: Some(Linear::init(3, 2, 1).unwrap()),
        };
        let mut p = params(&head);
        assert_eq!(p.len(), 1 + 6 + 2);
        p[0] = 4.0;
        set_params(&mut head, &p).unwrap();
        assert_eq!(params(&head), p);
        assert!(set_params(&mut head, &p[1..]).is_err());
        let e = check_trainable(&Aggregator::Mac { l2: L2Mode::None }).unwrap_err();
        assert!(e.to_string().contains("no parameters to train"), "{e}");
    }
}
