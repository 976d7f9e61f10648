//! The sequence graphs (seqvlad with and without non-local blocks, cat, mean, fc,
//! transformer) against the service's forward code, and every parameter's gradient against
//! central finite differences.

use super::tests::{netvlad, random_map, triplet_loss_f64};
use super::*;
use crate::aggregate::{Aggregator, Gem, L2Mode};
use crate::sequence::layers::tests::examples;
use crate::sequence::layers::SeqLayer;
use crate::train::net::SeqNet;
use crate::trainable::Layer;

const F: usize = 3;

fn gem() -> Aggregator {
    Aggregator::Gem(Gem {
        p: 3.0,
        l2: L2Mode::BeforePool,
        fc: None,
    })
}

/// Every sequence set-up, for every aggregator of [`SeqAggregator::ALL`]: the head, the
/// aggregator and each of its example layers.
fn setups(c: usize) -> Vec<(Aggregator, SeqAggregator, Option<SeqLayer>)> {
    let mut out = Vec::new();
    for &kind in SeqAggregator::ALL.iter() {
        let heads = match kind {
            SeqAggregator::Seqvlad => vec![netvlad(c)],
            SeqAggregator::Fc => vec![gem(), netvlad(c)],
            _ => vec![gem()],
        };
        for head in heads {
            let dim = head.output_dim(c);
            for layer in examples(kind, F, dim, c) {
                out.push((head.clone(), kind, layer));
            }
        }
    }
    out
}

fn net<'a>(head: &'a Aggregator, kind: SeqAggregator, layer: Option<&'a SeqLayer>) -> Net<'a> {
    Net {
        seq: Some(SeqNet {
            kind,
            frames: F,
            layer,
        }),
        ..Net::head(head)
    }
}

/// Units of F maps each, unit-major; the last unit's maps are of another size.
fn unit_maps(c: usize, units: usize) -> Vec<FeatureMap> {
    (0..units * F)
        .map(|i| {
            let (h, w) = if i >= (units - 1) * F { (2, 3) } else { (3, 4) };
            random_map(c, h, w, 40 + i as u64, true)
        })
        .collect()
}

fn plain(net: Net, maps: &[FeatureMap]) -> Vec<Vec<f32>> {
    maps.chunks(F)
        .map(|u| net.describe_plain(&u.iter().collect::<Vec<_>>()).unwrap())
        .collect()
}

#[test]
fn sequence_graphs_equal_the_service_forward() {
    let maps = unit_maps(4, 3);
    for (head, kind, layer) in setups(4) {
        let n = net(&head, kind, layer.as_ref());
        let got = describe(&Trainee::new(n).unwrap(), &maps)
            .unwrap()
            .to_vec2::<f32>()
            .unwrap();
        for (want, row) in plain(n, &maps).iter().zip(&got) {
            let err = want
                .iter()
                .zip(row)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(
                err < 1e-5,
                "{kind} on {}: engine vs service {err}",
                head.label()
            );
        }
    }
}

fn service_loss(n: Net, maps: &[FeatureMap], t: &[TripletSlots]) -> f64 {
    triplet_loss_f64(&plain(n, maps), t, 1.0)
}

#[test]
fn every_sequence_gradient_matches_central_finite_differences() {
    let maps = unit_maps(4, 4);
    let triplets = [[0, 1, 2], [0, 1, 3], [3, 2, 1]];
    for (head, kind, layer) in setups(4) {
        let n = net(&head, kind, layer.as_ref());
        let (loss, grad) = loss_and_grad(n, &maps, &triplets, 1.0, triplets.len()).unwrap();
        let want = service_loss(n, &maps, &triplets);
        assert!((loss - want).abs() < 1e-4, "{kind}: loss {loss} vs {want}");
        let base_head = head.flat_params();
        let base_layer = layer.as_ref().map_or(Vec::new(), SeqLayer::flat_params);
        assert_eq!(grad.len(), base_head.len() + base_layer.len(), "{kind}");
        let scale = grad.iter().fold(0.0f64, |m, g| m.max(f64::from(g.abs())));
        assert!(scale > 0.0, "{kind}: zero gradient");
        // The encoder's ReLU MLP has kinks within 1e-3 of these weights: a step that
        // crosses one is no derivative (at 1e-4 the differences agree; f32 noise is
        // ~1e-3 there, well inside the tolerance).
        let h = match kind {
            SeqAggregator::Transformer => 1e-4f32,
            _ => 1e-2,
        };
        for i in 0..grad.len() {
            let at = |d: f32| {
                let (mut hd, mut ly) = (head.clone(), layer.clone());
                if i < base_head.len() {
                    let mut p = base_head.clone();
                    p[i] += d;
                    hd.set_flat_params(&p).unwrap();
                } else {
                    let mut p = base_layer.clone();
                    p[i - base_head.len()] += d;
                    ly.as_mut().unwrap().set_flat_params(&p).unwrap();
                }
                service_loss(net(&hd, kind, ly.as_ref()), &maps, &triplets)
            };
            let fd = (at(h) - at(-h)) / (2.0 * f64::from(h));
            let err = (fd - f64::from(grad[i])).abs();
            assert!(
                err <= 2e-2 * scale,
                "{kind} on {} parameter {i}: finite difference {fd} vs engine {}",
                head.label(),
                grad[i]
            );
        }
    }
}

#[test]
fn a_batch_that_is_not_whole_units_is_refused() {
    let head = gem();
    let maps = unit_maps(4, 2);
    let n = net(&head, SeqAggregator::Mean, None);
    let e = describe(&Trainee::new(n).unwrap(), &maps[..4])
        .unwrap_err()
        .to_string();
    assert!(e.contains("not units of 3 frames"), "{e}");
    let e = Trainee::new(net(&head, SeqAggregator::Fc, None))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("needs its layer"), "{e}");
}
