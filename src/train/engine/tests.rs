//! The engine against the service's forward code and against central finite differences.

use super::*;
use crate::aggregate::{Aggregator, AggregatorKind};
use crate::rng::Rng;
use crate::trainable::Layer;

pub(super) fn random_map(c: usize, h: usize, w: usize, seed: u64, positive: bool) -> FeatureMap {
    let mut rng = Rng::new(seed);
    let data = (0..c * h * w)
        .map(|_| {
            let v = rng.range_f32(-1.0, 1.0);
            if positive {
                v.abs() + 0.05
            } else {
                v
            }
        })
        .collect();
    FeatureMap::new(c, h, w, data).unwrap()
}

/// A NetVLAD head of 3 clusters fitted on `c`-channel maps.
pub(super) fn netvlad(c: usize) -> Aggregator {
    Aggregator::Netvlad(crate::aggregate::NetVlad::example(c))
}

/// Every head with parameters to train, from every kind of [`AggregatorKind::ALL`].
fn all_heads(c: usize) -> Vec<Aggregator> {
    (AggregatorKind::ALL.iter())
        .flat_map(|&k| Aggregator::examples(k, c))
        .filter(Aggregator::is_trainable)
        .collect()
}

/// Each head's own graph (the [`crate::trainable::Layer`] of its unit) against its service
/// forward, on a batch of maps of two sizes.
#[test]
fn every_head_graph_equals_its_forward() {
    use crate::trainable::{checks, Array};
    for head in all_heads(5) {
        let mut ran = 0;
        for (h, w) in [(3, 4), (5, 6)] {
            let maps: Vec<_> = (0..3).map(|s| random_map(5, h, w, 30 + s, true)).collect();
            let data: Vec<f32> = maps.iter().flat_map(|m| m.data.iter().copied()).collect();
            let x = Array::new(&[3, 5, h, w], data).unwrap();
            if head.forward_batch(&x).is_err() {
                // A head fixed to one map size (MixVPR) refuses the others in both.
                assert!(
                    checks::graph_fails(&head, &x),
                    "{}: graph takes {h}×{w}",
                    head.label()
                );
                continue;
            }
            checks::graph_equals_forward(&head, &x, 1e-5);
            ran += 1;
        }
        assert!(ran > 0, "{}: no map size runs", head.label());
    }
}

/// The service's forward pass of the loss [`loss_and_grad`] trains, in f64 on its output.
fn service_loss(head: &Aggregator, maps: &[FeatureMap], t: &[TripletSlots], margin: f32) -> f64 {
    let d: Vec<Vec<f32>> = maps.iter().map(|m| head.aggregate(m).unwrap()).collect();
    triplet_loss_f64(&d, t, margin)
}

/// The triplet loss [`loss::triplet`] computes, in f64 over descriptor rows `d`, divided by
/// the number of triplets.
pub(super) fn triplet_loss_f64(d: &[Vec<f32>], t: &[TripletSlots], margin: f32) -> f64 {
    let dist = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (f64::from(x - y) + 1e-6).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    t.iter()
        .map(|&[q, p, n]| (dist(&d[q], &d[p]) - dist(&d[q], &d[n]) + f64::from(margin)).max(0.0))
        .sum::<f64>()
        / t.len() as f64
}

#[test]
fn forward_equals_the_service_forward() {
    let maps: Vec<_> = (0..3).map(|s| random_map(5, 5, 6, 10 + s, true)).collect();
    for head in all_heads(5) {
        let net = Trainee::new(Net::head(&head)).unwrap();
        let got = describe(&net, &maps).unwrap().to_vec2::<f32>().unwrap();
        for (m, row) in maps.iter().zip(&got) {
            let want = head.aggregate(m).unwrap();
            let err = want
                .iter()
                .zip(row)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(err < 1e-5, "{}: engine vs service {err}", head.label());
        }
    }
}

#[test]
fn maps_of_several_sizes_keep_their_order() {
    let head = netvlad(5);
    let maps = vec![
        random_map(5, 3, 4, 1, false),
        random_map(5, 2, 2, 2, false),
        random_map(5, 3, 4, 3, false),
    ];
    let got = describe(&Trainee::new(Net::head(&head)).unwrap(), &maps)
        .unwrap()
        .to_vec2::<f32>()
        .unwrap();
    for (m, row) in maps.iter().zip(&got) {
        let want = head.aggregate(m).unwrap();
        assert!(want.iter().zip(row).all(|(a, b)| (a - b).abs() < 1e-5));
    }
}

/// Every parameter's gradient against central differences of the service's loss.
#[test]
fn every_gradient_matches_central_finite_differences() {
    // 5×6 maps: CRN pools them to 2×3, so every filter tap sees data.
    let maps: Vec<_> = (0..5).map(|s| random_map(5, 5, 6, 20 + s, true)).collect();
    // Margins large enough that every triplet is active.
    let triplets = [[0, 1, 2], [0, 1, 3], [4, 2, 1]];
    for head in all_heads(5) {
        let (loss, grad) =
            loss_and_grad(Net::head(&head), &maps, &triplets, 1.0, triplets.len()).unwrap();
        let want = service_loss(&head, &maps, &triplets, 1.0);
        assert!(
            (loss - want).abs() < 1e-4,
            "{}: loss {loss} vs {want}",
            head.label()
        );
        let base = head.flat_params();
        let scale = grad.iter().fold(0.0f64, |m, g| m.max(f64::from(g.abs())));
        assert!(scale > 0.0, "{}: zero gradient", head.label());
        let h = 1e-2f32;
        for i in 0..base.len() {
            let at = |d: f32| {
                let mut moved = head.clone();
                let mut p = base.clone();
                p[i] += d;
                moved.set_flat_params(&p).unwrap();
                service_loss(&moved, &maps, &triplets, 1.0)
            };
            let fd = (at(h) - at(-h)) / (2.0 * f64::from(h));
            let err = (fd - f64::from(grad[i])).abs();
            assert!(
                err <= 1e-2 * scale,
                "{} parameter {i}: finite difference {fd} vs engine {}",
                head.label(),
                grad[i]
            );
        }
    }
}

#[test]
fn triplet_loss_by_hand() {
    let d = Tensor::from_slice(&[1.0f32, 0.0, 0.0, 1.0, 0.6, 0.8], (3, 2), &Device::Cpu).unwrap();
    let l = loss::triplet(&d, &[[0, 1, 2]], 0.1)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let want = 2f32.sqrt() - 0.8f32.sqrt() + 0.1;
    assert!((l - want).abs() < 1e-4, "{l} vs {want}");
    // A far negative: no loss.
    let far =
        Tensor::from_slice(&[1.0f32, 0.0, 1.0, 0.0, -1.0, 0.0], (3, 2), &Device::Cpu).unwrap();
    assert_eq!(
        loss::triplet(&far, &[[0, 1, 2]], 0.1)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap(),
        0.0
    );
}

#[test]
fn conv2d_kernel_gradient_matches_finite_differences() {
    for (side, pad) in [(3, 1), (5, 2), (7, 3)] {
        conv_check(side, pad);
    }
}

fn conv_check(side: usize, pad: usize) {
    let mut rng = Rng::new(3);
    let mut draw = |n: usize| {
        (0..n)
            .map(|_| rng.range_f32(-1.0, 1.0))
            .collect::<Vec<f32>>()
    };
    let ks = (4, 3, side, side);
    let (x, k, r) = (
        draw(2 * 3 * 2 * 3),
        draw(4 * 3 * side * side),
        draw(2 * 4 * 2 * 3),
    );
    let x = Tensor::from_slice(&x, (2, 3, 2, 3), &Device::Cpu).unwrap();
    let r = Tensor::from_slice(&r, (2, 4, 2, 3), &Device::Cpu).unwrap();
    let f = |k: &[f32]| -> f64 {
        let k = Tensor::from_slice(k, ks, &Device::Cpu).unwrap();
        let y = x.conv2d(&k, pad, 1, 1, 1).unwrap();
        f64::from(
            (y * &r)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap(),
        )
    };
    let var = candle_core::Var::from_slice(&k, ks, &Device::Cpu).unwrap();
    let y = x.conv2d(var.as_tensor(), pad, 1, 1, 1).unwrap();
    let g = (y * &r).unwrap().sum_all().unwrap().backward().unwrap();
    let g = g
        .get(&var)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    for i in 0..k.len() {
        let (mut a, mut b) = (k.clone(), k.clone());
        a[i] += 1e-2;
        b[i] -= 1e-2;
        let fd = (f(&a) - f(&b)) / 2e-2;
        assert!(
            (fd - f64::from(g[i])).abs() < 1e-3,
            "{side}×{side} kernel {i}: {fd} vs {}",
            g[i]
        );
    }
}
