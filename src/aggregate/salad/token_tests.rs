//! SALAD's global token: the map's class token when it has one, its mean otherwise.
use super::*;

#[test]
fn the_class_token_replaces_the_mean_as_in_the_original() {
    let s = Salad::example(5);
    let data: Vec<f32> = (0..5 * 12).map(|i| ((i * 7) % 11) as f32 * 0.1).collect();
    let map = FeatureMap::new(5, 3, 4, data).unwrap();
    let token = vec![0.9, -0.4, 0.3, 1.2, -0.7];
    let with = s
        .aggregate(&map.clone().with_token(token.clone()).unwrap())
        .unwrap();
    let without = s.aggregate(&map).unwrap();
    let g = s.token[1].out_dim;
    // The clusters' part is the map's alone; the token's part differs.
    assert_eq!(with[g..], without[g..]);
    assert!(with[..g]
        .iter()
        .zip(&without[..g])
        .any(|(a, b)| (a - b).abs() > 1e-3));
    // The original: cat(normalize(token_features(t)), clusters normalised one by one), then
    // normalised: m + 1 unit parts, so the token's part is normalize(g(t)) / sqrt(m + 1).
    let mut h = s.token[0].apply(&token);
    h.iter_mut().for_each(|v| *v = v.max(0.0));
    let mut t = s.token[1].apply(&h);
    l2_normalize(&mut t);
    let parts = (s.clusters() + 1) as f32;
    for (a, b) in with[..g].iter().zip(&t) {
        assert!(
            (a - b / parts.sqrt()).abs() < 1e-6,
            "{a} vs {}",
            b / parts.sqrt()
        );
    }
    let e = map.with_token(vec![0.0; 4]).unwrap_err().to_string();
    assert!(e.contains("4 values, the map 5 channels"), "{e}");
}
