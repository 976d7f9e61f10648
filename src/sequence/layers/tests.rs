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
    let e = layer.forward(&refs(&frames(3, 4, 1))).unwrap_err().to_string();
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
    e.blocks[0].qkv.weight[..2 * 64].iter_mut().for_each(|w| *w = 0.0);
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
        Encoder::new(
            EncoderShape {
                blocks: 2,
                ..shape
            },
            SeqInit::Random,
            5,
        )
        .unwrap(),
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
    let mut p = t.params();
    let per_block = 4 * 4 + (3 * 16 + 12) + (16 + 4) + (12 + 3) + (12 + 4);
    assert_eq!(p.len(), 4 + 3 * 4 + 2 * per_block);
    p[0] = 9.0;
    t.set_params(&p).unwrap();
    assert_eq!(t.params(), p);
    assert!(t.set_params(&p[1..]).is_err());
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
    assert_eq!(back.describe(), "fc 6→2");
}
