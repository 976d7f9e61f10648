use super::*;
use crate::aggregate::rrm::LayerNorm;
use crate::rng::Rng;

fn frames(n: usize, d: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut r = Rng::new(seed);
    (0..n)
        .map(|_| {
            let mut v: Vec<f32> = (0..d).map(|_| r.range_f32(0.0, 1.0)).collect();
            l2_normalize(&mut v);
            v
        })
        .collect()
}

fn refs(f: &[Vec<f32>]) -> Vec<&[f32]> {
    f.iter().map(Vec::as_slice).collect()
}

fn close(a: &[f32], b: &[f32], tol: f32) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() < tol, "{x} vs {y}");
    }
}

#[test]
fn fc_mean_start_is_the_mean_aggregator_and_random_is_order_sensitive() {
    let f = frames(3, 8, 1);
    let layer = SeqLayer::fc(3, 8, 8, SeqInit::Mean, 0).unwrap();
    let mut mean = vec![0f32; 8];
    for x in &f {
        mean.iter_mut().zip(x).for_each(|(m, v)| *m += v);
    }
    l2_normalize(&mut mean);
    close(&layer.forward(&refs(&f)).unwrap(), &mean, 1e-6);
    let random = SeqLayer::fc(3, 8, 5, SeqInit::Random, 2).unwrap();
    let d = random.forward(&refs(&f)).unwrap();
    assert_eq!(d.len(), 5);
    let rev: Vec<&[f32]> = refs(&f).into_iter().rev().collect();
    assert_ne!(random.forward(&rev).unwrap(), d);
    // The wrong count or size is refused with what the layer takes.
    let e = layer.forward(&refs(&f)[..2]).unwrap_err().to_string();
    assert!(e.contains("exactly 3 frames, got 2"), "{e}");
    let e = layer
        .forward(&refs(&frames(3, 4, 1)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("8 dimensions, got 4"), "{e}");
}

#[test]
fn encoder_with_uniform_attention_is_the_mean_of_the_normalised_tokens() {
    let shape = EncoderShape {
        frames: 3,
        dim: 8,
        heads: 2,
        blocks: 1,
        ff: 6,
    };
    let mut e = Encoder::new(shape, SeqInit::Mean, 3).unwrap();
    // Zero queries and keys: exactly uniform attention over CLS and the three frames.
    e.blocks[0].qkv.weight[..2 * 64]
        .iter_mut()
        .for_each(|w| *w = 0.0);
    let f = frames(3, 8, 4);
    let ln = LayerNorm::identity(8);
    let mut want = vec![0f32; 8];
    for x in &f {
        let mut n = x.clone();
        ln.apply(&mut n);
        want.iter_mut().zip(&n).for_each(|(w, v)| *w += v / 4.0);
    }
    close(&e.forward(&refs(&f)), &want, 1e-5);
    // With positions zero the mean start is order-free; random positions are not.
    let layer = SeqLayer::Transformer(e);
    let rev: Vec<&[f32]> = refs(&f).into_iter().rev().collect();
    close(
        &layer.forward(&refs(&f)).unwrap(),
        &layer.forward(&rev).unwrap(),
        1e-6,
    );
    let random = SeqLayer::Transformer(
        Encoder::new(EncoderShape { blocks: 2, ..shape }, SeqInit::Random, 5).unwrap(),
    );
    let a = random.forward(&refs(&f)).unwrap();
    let b = random.forward(&rev).unwrap();
    assert!(a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-4));
}

#[test]
fn encoder_attention_matches_a_hand_computed_case() {
    // One frame, one head, D = 2, one block with identity projections and an MLP of zero:
    // tokens [cls + p0, x + p1]; attention of each row over the two LN'd rows.
    let shape = EncoderShape {
        frames: 1,
        dim: 2,
        heads: 1,
        blocks: 1,
        ff: 1,
    };
    let mut e = Encoder::new(shape, SeqInit::Mean, 0).unwrap();
    let b = &mut e.blocks[0];
    b.qkv.weight = vec![1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0];
    e.cls = vec![1.0, 0.0];
    let x = [0.0f32, 2.0];
    // LN of [1, 0] is [1, -1] (to ε); of [0, 2] is [-1, 1].
    let h = [[1.0f32, -1.0], [-1.0, 1.0]];
    let s = 1.0 / 2f32.sqrt();
    let l0 = [s * 2.0, s * -2.0];
    let w0 = [1.0 / (1.0 + (l0[1] - l0[0]).exp()), 0.0];
    let w0 = [w0[0], 1.0 - w0[0]];
    let ctx = [
        w0[0] * h[0][0] + w0[1] * h[1][0],
        w0[0] * h[0][1] + w0[1] * h[1][1],
    ];
    let want = [1.0 + ctx[0], ctx[1]];
    close(&e.forward(&[&x]), &want, 1e-4);
}

#[test]
fn params_round_trip_and_bad_shapes_are_refused() {
    let shape = EncoderShape {
        frames: 2,
        dim: 4,
        heads: 2,
        blocks: 2,
        ff: 3,
    };
    let mut t = SeqLayer::Transformer(Encoder::new(shape, SeqInit::Random, 1).unwrap());
    let mut p = t.flat_params();
    let per_block = 4 * 4 + (3 * 16 + 12) + (16 + 4) + (12 + 3) + (12 + 4);
    assert_eq!(p.len(), 4 + 3 * 4 + 2 * per_block);
    p[0] = 9.0;
    t.set_flat_params(&p).unwrap();
    assert_eq!(t.flat_params(), p);
    assert!(t.set_flat_params(&p[1..]).is_err());
    let e = Encoder::new(EncoderShape { heads: 3, ..shape }, SeqInit::Mean, 0)
        .unwrap_err()
        .to_string();
    assert!(e.contains("3 attention heads do not divide"), "{e}");
    let SeqLayer::Transformer(mut bad) = t else {
        unreachable!()
    };
    bad.pos.pop();
    assert!(bad.check().is_err());
    let json = serde_json::to_string(&SeqLayer::fc(2, 3, 2, SeqInit::Mean, 0).unwrap()).unwrap();
    let back: SeqLayer = serde_json::from_str(&json).unwrap();
    assert_eq!(back.label(), "fc 6→2");
}

fn maps(n: usize, c: usize, h: usize, w: usize, seed: u64) -> Vec<crate::model::FeatureMap> {
    let mut r = Rng::new(seed);
    (0..n)
        .map(|_| {
            let data = (0..c * h * w).map(|_| r.range_f32(0.0, 1.0)).collect();
            crate::model::FeatureMap::new(c, h, w, data).unwrap()
        })
        .collect()
}

const MODES: [NonLocalMode; 3] = [
    NonLocalMode::Spatial,
    NonLocalMode::SpatialTemporal,
    NonLocalMode::SpatioTemporal,
];

#[test]
fn nonlocal_starts_as_the_identity_and_computes_the_embedded_gaussian() {
    let m = maps(3, 4, 2, 3, 1);
    let mr: Vec<_> = m.iter().collect();
    for mode in MODES {
        let nl = NonLocal::new(mode, 4, 2, 1.0, 0).unwrap();
        assert_eq!(nl.apply(&mr).unwrap(), m, "{mode}");
    }
    // One frame, two locations, C = C' = 1: z_i = x_i + r·(w_z·Σ_j s_ij g_j + b_z) with
    // s_ij = softmax_j((a x_i + a0)(b x_j + b0)).
    let x = [0.5f32, -1.0];
    let one = crate::model::FeatureMap::new(1, 1, 2, x.to_vec()).unwrap();
    let mut nl = NonLocal::new(NonLocalMode::Spatial, 1, 1, 2.0, 0).unwrap();
    let lin = |w: f32, b: f32| Linear {
        in_dim: 1,
        out_dim: 1,
        weight: vec![w],
        bias: vec![b],
    };
    let b = &mut nl.blocks[0];
    (b.theta, b.phi, b.g, b.out) = (
        lin(0.7, 0.1),
        lin(-0.4, 0.2),
        lin(1.3, -0.5),
        lin(0.9, 0.05),
    );
    let want: Vec<f32> = x
        .iter()
        .map(|&xi| {
            let q = 0.7 * xi + 0.1;
            let e: Vec<f32> = x.iter().map(|&xj| (q * (-0.4 * xj + 0.2)).exp()).collect();
            let y: f32 = x
                .iter()
                .zip(&e)
                .map(|(&xj, ej)| ej * (1.3 * xj - 0.5))
                .sum::<f32>()
                / e.iter().sum::<f32>();
            xi + 2.0 * (0.9 * y + 0.05)
        })
        .collect();
    close(&nl.apply(&[&one]).unwrap()[0].data, &want, 1e-6);
}

#[test]
fn nonlocal_blocks_follow_the_frames_order_and_attend_where_their_kind_says() {
    let m = maps(3, 4, 2, 3, 2);
    for mode in MODES {
        let nl = NonLocal::drawn(mode, 4, 3);
        let out = nl.apply(&m.iter().collect::<Vec<_>>()).unwrap();
        let rev = nl.apply(&m.iter().rev().collect::<Vec<_>>()).unwrap();
        for (a, b) in out.iter().zip(rev.iter().rev()) {
            close(&a.data, &b.data, 1e-5);
        }
        // Changing frame 2 changes frame 0's output only when blocks attend across frames.
        let mut other = m.clone();
        other[2] = maps(1, 4, 2, 3, 9).remove(0);
        let changed = nl.apply(&other.iter().collect::<Vec<_>>()).unwrap();
        assert_eq!(
            changed[0] == out[0],
            mode == NonLocalMode::Spatial,
            "{mode}: frame 0 after frame 2 changed"
        );
        assert_ne!(out[0], m[0], "{mode}: a trained block changes the map");
    }
}

#[test]
fn nonlocal_refuses_what_it_cannot_take() {
    let e = NonLocal::new(NonLocalMode::Spatial, 4, 5, 1.0, 0).unwrap_err();
    assert!(e.to_string().contains("1 to 4 channels"), "{e}");
    let nl = NonLocal::new(NonLocalMode::SpatioTemporal, 4, 2, 1.0, 0).unwrap();
    let (a, b) = (maps(1, 4, 2, 3, 1), maps(1, 4, 3, 2, 1));
    let e = nl.apply(&[&a[0], &b[0]]).unwrap_err().to_string();
    assert!(e.contains("one map shape"), "{e}");
    let e = nl
        .apply(&[&maps(1, 3, 2, 2, 1)[0]])
        .unwrap_err()
        .to_string();
    assert!(e.contains("take 4-channel maps"), "{e}");
    let layer = SeqLayer::NonLocal(nl.clone());
    assert_eq!(layer.frames(), None);
    layer.fits(SeqAggregator::Seqvlad, 7, "x").unwrap();
    let e = layer
        .fits(SeqAggregator::Fc, 3, "x")
        .unwrap_err()
        .to_string();
    assert!(e.contains("belongs to --seq-aggregator seqvlad"), "{e}");
    let e = layer.forward(&[&[0.0; 4]]).unwrap_err().to_string();
    assert!(e.contains("run on the frames' maps"), "{e}");
    let back: SeqLayer = serde_json::from_str(&serde_json::to_string(&layer).unwrap()).unwrap();
    assert_eq!(back, layer);
    assert_eq!(
        back.label(),
        "non-local 3d (4→2 channels, residual weight 1)"
    );
    let mut bad = nl;
    bad.blocks[0].attend = nonlocal::Attend::Spatial;
    assert!(SeqLayer::NonLocal(bad).check().is_err());
    let p = layer.flat_params();
    assert_eq!(p.len(), 3 * (4 * 2 + 2) + (2 * 4 + 4));
}

/// An encoder whose CLS token and positions are of unit size: LayerNorm of a near-zero row
/// (as both starts have) has a slope of up to 1/√ε, where a finite difference of any useful
/// step is not the derivative.
fn unit_token_encoder(shape: EncoderShape, init: SeqInit, seed: u64) -> SeqLayer {
    let mut e = Encoder::new(shape, init, seed).unwrap();
    let mut r = Rng::new(seed);
    e.cls.iter_mut().for_each(|v| *v = r.range_f32(-1.0, 1.0));
    e.pos.iter_mut().for_each(|v| *v = r.range_f32(-1.0, 1.0));
    SeqLayer::Transformer(e)
}

/// The layers (none where the aggregator has none) the tests every sequence aggregator
/// gets run for `kind`, over `frames` frame descriptors of `dim` values from maps of
/// `channels` channels. An aggregator missing here does not compile.
pub(crate) fn examples(
    kind: SeqAggregator,
    frames: usize,
    dim: usize,
    channels: usize,
) -> Vec<Option<SeqLayer>> {
    let shape = EncoderShape {
        frames,
        dim,
        heads: 2,
        blocks: 2,
        ff: 5,
    };
    match kind {
        SeqAggregator::Seqvlad => std::iter::once(None)
            .chain((NonLocalMode::ALL.iter().enumerate()).map(|(i, &mode)| {
                Some(SeqLayer::NonLocal(NonLocal::drawn(
                    mode,
                    channels,
                    8 + i as u64,
                )))
            }))
            .collect(),
        SeqAggregator::Cat | SeqAggregator::Mean => vec![None],
        SeqAggregator::Fc => {
            let out = if dim == channels { 3 } else { 2 };
            vec![Some(
                SeqLayer::fc(frames, dim, out, SeqInit::Random, 4).unwrap(),
            )]
        }
        SeqAggregator::Transformer => vec![
            Some(unit_token_encoder(shape, SeqInit::Random, 6)),
            Some(unit_token_encoder(shape, SeqInit::Mean, 7)),
        ],
        // Clip descriptors come from a whole-clip model: nothing here to train.
        SeqAggregator::Clip => Vec::new(),
    }
}

/// Each trainable sequence layer's graph against its service forward, and its parameter
/// order, for every aggregator of [`SeqAggregator::ALL`].
#[cfg(feature = "train")]
#[test]
fn every_sequence_layer_graph_equals_its_forward() {
    use crate::trainable::checks;
    let (b, f, c) = (2, 3, 4);
    let mut r = Rng::new(3);
    let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| r.range_f32(-1.0, 1.0)).collect() };
    for &kind in SeqAggregator::ALL.iter() {
        for layer in examples(kind, f, c, c).into_iter().flatten() {
            let x = match layer {
                SeqLayer::NonLocal(_) => Array::new(&[b, f, c, 2, 3], draw(b * f * c * 6)),
                _ => Array::new(&[b, f, c], draw(b * f * c)),
            }
            .unwrap();
            checks::graph_equals_forward(&layer, &x, 1e-5);
        }
    }
}

/// Every example layer's parameters, tensor for tensor, for every aggregator.
#[test]
fn every_sequence_layer_lists_its_parameters_once_in_order() {
    for &kind in SeqAggregator::ALL.iter() {
        for mut layer in examples(kind, 3, 4, 4).into_iter().flatten() {
            crate::trainable::checks::params_round_trip(&mut layer);
        }
    }
}
