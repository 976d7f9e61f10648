//! Tests of [`super`]: the forward pass against the formula, fitting, errors.

use super::super::pooling::tests::{assert_close, random_map};
use super::*;

fn unit(v: &[f64]) -> Vec<f64> {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    v.iter().map(|x| x / n).collect()
}

/// The NetVLAD formula, loop by loop in f64.
fn naive_forward(vlad: &NetVlad, map: &FeatureMap) -> Vec<f64> {
    let (k, c) = (vlad.clusters, vlad.channels);
    let cent: Vec<Vec<f64>> = vlad
        .centroids
        .chunks(c)
        .map(|r| r.iter().map(|&v| v as f64).collect())
        .collect();
    let w: Vec<Vec<f64>> = vlad
        .assignment
        .chunks(c)
        .map(|r| r.iter().map(|&v| v as f64).collect())
        .collect();
    let mut out = vec![0.0; k * c];
    for loc in 0..map.locations() {
        let x = unit(&map.local(loc).iter().map(|&v| v as f64).collect::<Vec<_>>());
        let logits: Vec<f64> = (0..k)
            .map(|j| (0..c).map(|i| x[i] * w[j][i]).sum::<f64>())
            .collect();
        let z: f64 = logits.iter().map(|v| v.exp()).sum();
        for j in 0..k {
            for i in 0..c {
                out[j * c + i] += logits[j].exp() / z * (x[i] - cent[j][i]);
            }
        }
    }
    let intra: Vec<f64> = out.chunks(c).flat_map(unit).collect();
    unit(&intra)
}

fn fitted(c: usize, k: usize) -> (NetVlad, Vec<FeatureMap>) {
    let maps: Vec<_> = (0..6).map(|s| random_map(c, 5, 6, 40 + s)).collect();
    let (sample, ch) = sample_local_features(&maps, 1000, 3);
    (
        NetVlad::fit(&sample, ch, k, 50, 5, DEFAULT_ASSIGNMENT_SCALE).unwrap(),
        maps,
    )
}

#[test]
fn forward_matches_naive_formula() {
    let (vlad, maps) = fitted(8, 5);
    for map in maps
        .iter()
        .take(2)
        .chain([&random_map(8, 3, 7, 1), &random_map(8, 1, 1, 2)])
    {
        let v = vlad.forward(map).unwrap();
        assert_eq!(v.len(), 40);
        assert_close(&v, &naive_forward(&vlad, map), 1e-5);
    }
}

#[test]
fn forward_hand_computed_one_location() {
    // One cluster: assignment 1, V = x̂ − c. x = (3,4) → x̂ = (0.6,0.8), c = (0.6,0) →
    // V = (0,0.8) → intra/L2 → (0,1). Two clusters far apart with a huge alpha: the
    // location goes to its own cluster only; the other's residual is 0 times anything.
    let map = FeatureMap::new(2, 1, 1, vec![3.0, 4.0]).unwrap();
    let one = NetVlad {
        clusters: 1,
        channels: 2,
        centroids: vec![0.6, 0.0],
        alpha: 1.0,
        assignment: vec![1.0, 0.0],
    };
    assert_close(&one.forward(&map).unwrap(), &[0.0, 1.0], 1e-6);
    let two = NetVlad {
        clusters: 2,
        channels: 2,
        centroids: vec![0.0, 1.0, -1.0, 0.0],
        alpha: 100.0,
        assignment: vec![0.0, 100.0, -100.0, 0.0],
    };
    // Cluster 0 (ĉ=(0,1), dot 0.8) wins over cluster 1 (dot −0.6): V_0 = (0.6,−0.2)/√0.4.
    let s = 0.4f64.sqrt();
    assert_close(
        &two.forward(&map).unwrap(),
        &[0.6 / s, -0.2 / s, 0.0, 0.0],
        1e-5,
    );
}

#[test]
fn assignment_is_scale_alpha_chat_and_old_json_reads_as_2_alpha() {
    let maps: Vec<_> = (0..6).map(|s| random_map(8, 5, 6, 40 + s)).collect();
    let (sample, c) = sample_local_features(&maps, 1000, 3);
    let one = NetVlad::fit(&sample, c, 5, 50, 5, 1.0).unwrap();
    let two = NetVlad::fit(&sample, c, 5, 50, 5, 2.0).unwrap();
    assert_eq!(
        (one.centroids.clone(), one.alpha),
        (two.centroids.clone(), two.alpha)
    );
    let chat = scaled_unit_rows(&one.centroids, c, 1.0);
    for ((w1, w2), h) in one.assignment.iter().zip(&two.assignment).zip(&chat) {
        assert!((w1 - one.alpha * h).abs() < 1e-4 && (w2 - 2.0 * one.alpha * h).abs() < 1e-4);
    }
    assert!(NetVlad::fit(&sample, c, 5, 50, 5, 0.0).is_err());
    // A database written before the weights were stored keeps its 2α·ĉ assignment.
    let old = serde_json::json!({"clusters": 5, "channels": c, "centroids": one.centroids, "alpha": one.alpha});
    let read: NetVlad = serde_json::from_value(old).unwrap();
    assert_eq!(
        read.assignment,
        scaled_unit_rows(&one.centroids, c, 2.0 * one.alpha)
    );
    let round: NetVlad = serde_json::from_str(&serde_json::to_string(&one).unwrap()).unwrap();
    assert_eq!(round, one);
    assert_ne!(
        one.forward(&maps[0]).unwrap(),
        two.forward(&maps[0]).unwrap()
    );
}

#[test]
fn alpha_matches_naive_formula() {
    let maps: Vec<_> = (0..6).map(|s| random_map(8, 5, 6, 40 + s)).collect();
    let (sample, c) = sample_local_features(&maps, 1000, 3);
    let vlad = NetVlad::fit(&sample, c, 5, 50, 5, DEFAULT_ASSIGNMENT_SCALE).unwrap();
    let chat: Vec<Vec<f64>> = vlad
        .centroids
        .chunks(c)
        .map(|r| unit(&r.iter().map(|&v| v as f64).collect::<Vec<_>>()))
        .collect();
    let mut gap = 0.0;
    for x in sample.chunks(c) {
        let mut dots: Vec<f64> = chat
            .iter()
            .map(|h| h.iter().zip(x).map(|(a, &b)| a * b as f64).sum())
            .collect();
        dots.sort_by(|a, b| b.partial_cmp(a).unwrap());
        gap += dots[0] - dots[1];
    }
    let want = -(0.01f64.ln()) / (gap / (sample.len() / c) as f64);
    assert!(
        (vlad.alpha as f64 - want).abs() < 1e-4 * want,
        "{} vs {want}",
        vlad.alpha
    );
}

#[test]
fn descriptor_ignores_location_order() {
    let (vlad, maps) = fitted(8, 5);
    let map = &maps[0];
    let mut order: Vec<usize> = (0..map.locations()).collect();
    Rng::new(9).shuffle(&mut order);
    let hw = map.locations();
    let mut data = vec![0.0; map.data.len()];
    for (dst, &src) in order.iter().enumerate() {
        for ch in 0..8 {
            data[ch * hw + dst] = map.data[ch * hw + src];
        }
    }
    assert_ne!(data, map.data);
    let shuffled = FeatureMap::new(8, map.height, map.width, data).unwrap();
    let (a, b) = (vlad.forward(map).unwrap(), vlad.forward(&shuffled).unwrap());
    a.iter()
        .zip(&b)
        .for_each(|(x, y)| assert!((x - y).abs() < 1e-6));
}

#[test]
fn sampling_follows_dvgb() {
    let maps: Vec<_> = (0..5).map(|s| random_map(3, 10, 12, s)).collect();
    // 250 → 3 images × 100 locations, truncated to 250; every row is a unit vector
    // equal to the normalised local of some map.
    let (s, c) = sample_local_features(&maps, 250, 1);
    assert_eq!((s.len(), c), (250 * 3, 3));
    for row in s.chunks(3) {
        assert!((row.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-5);
    }
    // More asked than available: all 5 maps, 100 of 120 locations each.
    assert_eq!(sample_local_features(&maps, 10_000, 1).0.len(), 500 * 3);
    // Small maps give all their locations (3×4=12 each).
    let small: Vec<_> = (0..2).map(|s| random_map(3, 3, 4, s)).collect();
    assert_eq!(sample_local_features(&small, 50_000, 1).0.len(), 24 * 3);
    assert_eq!(
        sample_local_features(&maps, 300, 7),
        sample_local_features(&maps, 300, 7)
    );
}

#[test]
fn errors_name_their_cause() {
    let e = |r: Result<NetVlad>| r.unwrap_err().to_string();
    assert!(e(NetVlad::fit(&[1.0; 6], 3, 4, 10, 0, 1.0)).contains("at least 4 sampled features"));
    assert!(e(NetVlad::fit(&[1.0; 6], 0, 1, 10, 0, 1.0)).contains("channels > 0"));
    assert!(e(NetVlad::fit(&[1.0; 6], 3, 0, 10, 0, 1.0)).contains("clusters >= 1"));
    assert!(e(NetVlad::fit(&[1.0; 7], 3, 1, 10, 0, 1.0)).contains("not a multiple of 3"));
    assert!(e(NetVlad::fit(&[1.0; 12], 3, 2, 10, 0, 1.0)).contains("cannot set alpha"));
    let (vlad, _) = fitted(8, 5);
    let r = vlad.forward(&random_map(4, 2, 2, 0));
    assert!(r
        .unwrap_err()
        .to_string()
        .contains("4 channels but NetVLAD was fitted on 8"));
    let short = NetVlad {
        assignment: vec![0.0; 3],
        ..vlad.clone()
    };
    assert!(short
        .forward(&random_map(8, 2, 2, 0))
        .unwrap_err()
        .to_string()
        .contains("assignment weights"));
    let broken = NetVlad {
        centroids: vec![0.0; 3],
        ..vlad
    };
    assert!(broken
        .forward(&random_map(8, 2, 2, 0))
        .unwrap_err()
        .to_string()
        .contains("centroid values"));
}
