//! CRN's fixed matrices and its parameter count against PyTorch's.
use super::*;

#[test]
fn pooling_and_upsampling_matrices_follow_pytorch() {
    // ceil_mode windows of 3 at stride 2 over 5 cells: [0,3), [2,5); over 6: + [4,6).
    let (r, m) = pool_matrix(5);
    assert_eq!(r, 2);
    assert_eq!(&m[..5], &[1.0 / 3.0, 1.0 / 3.0, 1.0 / 3.0, 0.0, 0.0]);
    let (r, m) = pool_matrix(6);
    assert_eq!(r, 3);
    assert_eq!(&m[12..], &[0.0, 0.0, 0.0, 0.0, 0.5, 0.5]);
    // 2 → 4 (scale 2): sources -0.25→0, 0.25, 0.75, 1.25→ clamped to the last.
    let u = upsample_matrix(4, 2);
    assert_eq!(u, [1.0, 0.0, 0.75, 0.25, 0.25, 0.75, 0.0, 1.0]);
}

#[test]
fn the_parameter_count_is_the_benchmarks() {
    // CRN(clusters_num=K, dim=C): NetVLAD's conv (K·C) and centroids (K·C), the filters
    // C·32·9+32, C·32·25+32, C·20·49+20, and acc_w 84+1.
    let (k, c) = (4usize, 6usize);
    let vlad = NetVlad {
        clusters: k,
        channels: c,
        centroids: vec![0.0; k * c],
        alpha: 1.0,
        assignment: vec![0.0; k * c],
    };
    let crn = Crn::new(vlad, 1);
    crn.check().unwrap();
    let want = 2 * k * c + (c * 32 * 9 + 32) + (c * 32 * 25 + 32) + (c * 20 * 49 + 20) + 85;
    assert_eq!(crn.parameter_count(), want);
}
