//! The triplet margin loss of DVGB (`nn.TripletMarginLoss(margin, p=2, reduction="sum")`
//! divided by the number of triplets) and its gradient with respect to the descriptors.

/// `torch.pairwise_distance`'s ε, added to the difference before the norm.
const PAIRWISE_EPS: f32 = 1e-6;

/// `x − y + ε` and its norm.
fn diff(x: &[f32], y: &[f32]) -> (Vec<f32>, f32) {
    let d: Vec<f32> = x.iter().zip(y).map(|(a, b)| a - b + PAIRWISE_EPS).collect();
    let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
    (d, n)
}

/// `max(‖q−p‖ − ‖q−n‖ + margin, 0)` for one (query, positive, negative) triplet; when it is
/// positive, adds `weight ×` its gradient to `gq`, `gp` and `gn`. Returns the loss.
#[allow(clippy::too_many_arguments)]
pub fn triplet(
    q: &[f32],
    p: &[f32],
    n: &[f32],
    margin: f32,
    weight: f32,
    gq: &mut [f32],
    gp: &mut [f32],
    gn: &mut [f32],
) -> f32 {
    let (dp, np) = diff(q, p);
    let (dn, nn) = diff(q, n);
    let l = np - nn + margin;
    if l <= 0.0 {
        return 0.0;
    }
    let (sp, sn) = (
        if np > 0.0 { weight / np } else { 0.0 },
        if nn > 0.0 { weight / nn } else { 0.0 },
    );
    for i in 0..q.len() {
        gq[i] += sp * dp[i] - sn * dn[i];
        gp[i] -= sp * dp[i];
        gn[i] += sn * dn[i];
    }
    l
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hand_computed_and_gradient_by_finite_differences() {
        let (q, p, n) = ([1.0f32, 0.0], [0.0f32, 1.0], [0.6f32, 0.8]);
        let mut g = [[0.0f32; 2]; 3];
        let [gq, gp, gn] = &mut g;
        let l = triplet(&q, &p, &n, 0.1, 1.0, gq, gp, gn);
        let want = 2f32.sqrt() - 0.8f32.sqrt() + 0.1;
        assert!((l - want).abs() < 1e-4, "{l} vs {want}");
        // Far negative: no loss, no gradient.
        let mut z = [[0.0f32; 2]; 3];
        let [a, b, c] = &mut z;
        assert_eq!(triplet(&q, &q, &[-1.0, 0.0], 0.1, 1.0, a, b, c), 0.0);
        assert_eq!(z, [[0.0; 2]; 3]);
        let f = |q: [f32; 2], p: [f32; 2], n: [f32; 2]| {
            let mut s = [[0.0f32; 2]; 3];
            let [a, b, c] = &mut s;
            triplet(&q, &p, &n, 0.1, 1.0, a, b, c) as f64
        };
        let h = 1e-3;
        for i in 0..2 {
            let mut qa = q;
            let mut qb = q;
            qa[i] += h;
            qb[i] -= h;
            let fd = (f(qa, p, n) - f(qb, p, n)) / (2.0 * h as f64);
            assert!(
                (fd - g[0][i] as f64).abs() < 1e-2,
                "q[{i}]: {fd} vs {}",
                g[0][i]
            );
            let (mut pa, mut pb) = (p, p);
            pa[i] += h;
            pb[i] -= h;
            let fd = (f(q, pa, n) - f(q, pb, n)) / (2.0 * h as f64);
            assert!((fd - g[1][i] as f64).abs() < 1e-2);
            let (mut na, mut nb) = (n, n);
            na[i] += h;
            nb[i] -= h;
            let fd = (f(q, p, na) - f(q, p, nb)) / (2.0 * h as f64);
            assert!((fd - g[2][i] as f64).abs() < 1e-2);
        }
    }
}
