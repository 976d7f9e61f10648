//! The sequence graphs (seqvlad with and without non-local blocks, cat, mean, fc,
//! transformer) against the service's forward code, and every parameter's gradient against
//! central finite differences.

use super::tests::{netvlad, random_map, triplet_loss_f64};
use super::*;
use crate::aggregate::{Aggregator, L2Mode};
use crate::sequence::layers::{Encoder, EncoderShape, NonLocal, NonLocalMode, SeqInit, SeqLayer};
use crate::train::params::{params, set_params};

const F: usize = 3;

fn gem() -> Aggregator {
    Aggregator::Gem {
        p: 3.0,
        l2: L2Mode::BeforePool,
        fc: None,
    }
}

/// An encoder whose CLS token and positions are of unit size: LayerNorm of a near-zero row
/// (as both starts have) has a slope of up to 1/√ε, where a finite difference of any useful
/// step is not the derivative.
fn encoder(shape: EncoderShape, init: SeqInit, seed: u64) -> SeqLayer {
    let mut e = Encoder::new(shape, init, seed).unwrap();
    let mut r = crate::rng::Rng::new(seed);
    e.cls.iter_mut().for_each(|v| *v = r.range_f32(-1.0, 1.0));
    e.pos.iter_mut().for_each(|v| *v = r.range_f32(-1.0, 1.0));
    SeqLayer::Transformer(e)
}

/// Every sequence set-up: the head, the aggregator and its layer.
fn setups(c: usize) -> Vec<(Aggregator, SeqAggregator, Option<SeqLayer>)> {
    let shape = EncoderShape {
        frames: F,
        dim: c,
        heads: 2,
        blocks: 2,
        ff: 5,
    };
    vec![
        (netvlad(c), SeqAggregator::Seqvlad, None),
        (
            netvlad(c),
            SeqAggregator::Seqvlad,
            Some(SeqLayer::NonLocal(NonLocal::drawn(
                NonLocalMode::Spatial,
                c,
                8,
            ))),
        ),
        (
            netvlad(c),
            SeqAggregator::Seqvlad,
            Some(SeqLayer::NonLocal(NonLocal::drawn(
                NonLocalMode::SpatialTemporal,
                c,
                9,
            ))),
        ),
        (
            netvlad(c),
            SeqAggregator::Seqvlad,
            Some(SeqLayer::NonLocal(NonLocal::drawn(
                NonLocalMode::SpatioTemporal,
                c,
                10,
            ))),
        ),
        (gem(), SeqAggregator::Cat, None),
        (gem(), SeqAggregator::Mean, None),
        (
            gem(),
            SeqAggregator::Fc,
            Some(SeqLayer::fc(F, c, 3, SeqInit::Random, 4).unwrap()),
        ),
        (
            netvlad(c),
            SeqAggregator::Fc,
            Some(SeqLayer::fc(F, 3 * c, 2, SeqInit::Random, 5).unwrap()),
        ),
        (
            gem(),
            SeqAggregator::Transformer,
            Some(encoder(shape, SeqInit::Random, 6)),
        ),
        (
            gem(),
            SeqAggregator::Transformer,
            Some(encoder(shape, SeqInit::Mean, 7)),
        ),
    ]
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
                head.name()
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
        let base_head = params(&head);
        let base_layer = layer.as_ref().map_or(Vec::new(), SeqLayer::params);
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
                    set_params(&mut hd, &p).unwrap();
                } else {
                    let mut p = base_layer.clone();
                    p[i - base_head.len()] += d;
                    ly.as_mut().unwrap().set_params(&p).unwrap();
                }
                service_loss(net(&hd, kind, ly.as_ref()), &maps, &triplets)
            };
            let fd = (at(h) - at(-h)) / (2.0 * f64::from(h));
            let err = (fd - f64::from(grad[i])).abs();
            assert!(
                err <= 2e-2 * scale,
                "{kind} on {} parameter {i}: finite difference {fd} vs engine {}",
                head.name(),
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
