//! Pooling against naive formulas and hand-computed values.
use super::*;
use crate::rng::Rng;

/// A random C×H×W map with values in [-1, 1).
pub(crate) fn random_map(c: usize, h: usize, w: usize, seed: u64) -> FeatureMap {
    let mut rng = Rng::new(seed);
    let data = (0..c * h * w).map(|_| rng.range_f32(-1.0, 1.0)).collect();
    FeatureMap::new(c, h, w, data).unwrap()
}

pub(crate) fn assert_close(a: &[f32], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len());
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!((*x as f64 - y).abs() <= tol, "index {i}: {x} vs {y}");
    }
}

/// Locals as f64 rows (one per location), L2-normalised for `before_pool`.
fn locals(map: &FeatureMap, l2: L2Mode) -> Vec<Vec<f64>> {
    (0..map.locations())
        .map(|loc| {
            let v: Vec<f64> = map.local(loc).iter().map(|&x| x as f64).collect();
            let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            if l2 == L2Mode::BeforePool {
                v.iter().map(|x| x / n).collect()
            } else {
                v
            }
        })
        .collect()
}

fn unit(v: Vec<f64>) -> Vec<f64> {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    v.into_iter().map(|x| x / n).collect()
}

const MODES: [L2Mode; 3] = [L2Mode::BeforePool, L2Mode::AfterPool, L2Mode::None];

#[test]
fn gem_mac_spoc_match_naive_formulas() {
    for (i, (c, h, w)) in [(5, 3, 4), (8, 1, 1), (3, 6, 2)].into_iter().enumerate() {
        let map = random_map(c, h, w, i as u64);
        for l2 in MODES {
            let xs = locals(&map, l2);
            let n = xs.len() as f64;
            for p in [3.0f32, 1.5] {
                let want: Vec<f64> = (0..c)
                    .map(|ch| {
                        (xs.iter()
                            .map(|x| x[ch].max(1e-6).powf(p as f64))
                            .sum::<f64>()
                            / n)
                            .powf(1.0 / p as f64)
                    })
                    .collect();
                assert_close(&gem(&map, p, l2), &unit(want), 1e-5);
            }
            let want: Vec<f64> = (0..c)
                .map(|ch| xs.iter().map(|x| x[ch]).fold(f64::MIN, f64::max))
                .collect();
            assert_close(&mac(&map, l2), &unit(want), 1e-6);
            let want: Vec<f64> = (0..c)
                .map(|ch| xs.iter().map(|x| x[ch]).sum::<f64>() / n)
                .collect();
            assert_close(&spoc(&map, l2), &unit(want), 1e-5);
        }
    }
}

#[test]
fn pooling_hand_computed_2x2() {
    // Channel 0 = [1 2; 3 4], channel 1 = [0 0; 0 2]: locals (1,0) (2,0) (3,0) (4,2).
    let map = FeatureMap::new(2, 2, 2, vec![1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 0.0, 2.0]).unwrap();
    // MAC (4,2) → /√20.
    assert_close(&mac(&map, L2Mode::None), &[0.894427, 0.447214], 1e-5);
    // SPoC (2.5, 0.5) → /√6.5.
    assert_close(&spoc(&map, L2Mode::AfterPool), &[0.980581, 0.196116], 1e-5);
    // GeM p=3: ((1+8+27+64)/4)^(1/3) = 25^(1/3) = 2.924018, ((3·1e-18+8)/4)^(1/3) = 2^(1/3).
    let g = (2.924018f64, 1.259921f64);
    let n = (g.0 * g.0 + g.1 * g.1).sqrt();
    assert_close(&gem(&map, 3.0, L2Mode::None), &[g.0 / n, g.1 / n], 1e-5);
    // before_pool SPoC: locals become (1,0)×3 and (2,1)/√5 → mean (0.973607, 0.111803).
    let s = (0.973607f64, 0.111803f64);
    let n = (s.0 * s.0 + s.1 * s.1).sqrt();
    assert_close(&spoc(&map, L2Mode::BeforePool), &[s.0 / n, s.1 / n], 1e-5);
}

#[test]
fn rmac_regions_hand_computed() {
    let r = |y, x, size| Region { y, x, size };
    // 3×5: steps=2 → Wd=1. l=1: side 3 at cols {0,2}; l=2: side 2, rows {0,1} ×
    // cols {0,1,3} (b=1.5); l=3: side 1, rows {0,1,2} × cols {0,1,2,4} (b=4/3).
    let mut want = vec![r(0, 0, 3), r(0, 2, 3)];
    for y in [0, 1] {
        want.extend([0, 1, 3].map(|x| r(y, x, 2)));
    }
    for y in [0, 1, 2] {
        want.extend([0, 1, 2, 4].map(|x| r(y, x, 1)));
    }
    assert_eq!(rmac_regions(3, 5), want);
    // 7×4: steps=2 → Hd=1. l=1: side 4 at rows {0,3}; l=2: side 2, rows {0,2,5}
    // (b=2.5) × cols {0,2}; l=3: side 2, rows {0,1,3,5} (b=5/3) × cols {0,1,2}.
    let mut want = vec![r(0, 0, 4), r(3, 0, 4)];
    for y in [0, 2, 5] {
        want.extend([0, 2].map(|x| r(y, x, 2)));
    }
    for y in [0, 1, 3, 5] {
        want.extend([0, 1, 2].map(|x| r(y, x, 2)));
    }
    assert_eq!(rmac_regions(7, 4), want);
    // 1×1: l=1 is the single cell; l=2,3 have side floor(2/3)=floor(2/4)=0 → skipped.
    assert_eq!(rmac_regions(1, 1), vec![r(0, 0, 1)]);
}

/// cirtorch's rmac written out in f64 with its own region arithmetic.
fn naive_rmac(map: &FeatureMap, l2: L2Mode) -> Vec<f64> {
    let (c, h, w) = (map.channels, map.height, map.width);
    let xs = locals(map, l2);
    let region = |y0: usize, x0: usize, rh: usize, rw: usize| {
        let mut v = vec![f64::MIN; c];
        for y in y0..y0 + rh {
            for x in x0..x0 + rw {
                for ch in 0..c {
                    v[ch] = v[ch].max(xs[y * w + x][ch]);
                }
            }
        }
        let n = v.iter().map(|a| a * a).sum::<f64>().sqrt();
        v.into_iter().map(|a| a / (n + 1e-6)).collect::<Vec<_>>()
    };
    let wm = h.min(w) as f64;
    let scores: Vec<f64> = (2..=7)
        .map(|s| {
            let b = (h.max(w) as f64 - wm) / (s as f64 - 1.0);
            ((wm * wm - wm * b) / (wm * wm) - 0.4).abs()
        })
        .collect();
    let idx = (0..6).fold(0, |best, i| if scores[i] < scores[best] { i } else { best });
    let wd = if h < w { idx + 1 } else { 0 };
    let hd = if h > w { idx + 1 } else { 0 };
    let mut v = region(0, 0, h, w);
    for l in 1..=3usize {
        let wl = (2.0 * wm / (l as f64 + 1.0)).floor();
        let wl2 = (wl / 2.0 - 1.0).floor();
        let cen = |len: usize, d: usize| -> Vec<usize> {
            let b = if l + d == 1 {
                0.0
            } else {
                (len as f64 - wl) / (l + d - 1) as f64
            };
            (0..l + d)
                .map(|i| ((wl2 + i as f64 * b).floor() - wl2) as usize)
                .collect()
        };
        for &i in &cen(h, hd) {
            for &j in &cen(w, wd) {
                if wl == 0.0 {
                    continue;
                }
                let vt = region(i, j, wl as usize, wl as usize);
                v.iter_mut().zip(vt).for_each(|(a, b)| *a += b);
            }
        }
    }
    unit(v)
}

#[test]
fn rmac_matches_naive_port_on_non_square_maps() {
    for (i, (h, w)) in [(3, 5), (7, 4), (1, 1), (4, 4), (30, 40), (2, 9)]
        .into_iter()
        .enumerate()
    {
        let map = random_map(6, h, w, 100 + i as u64);
        for l2 in MODES {
            assert_close(&rmac(&map, l2), &naive_rmac(&map, l2), 1e-5);
        }
    }
}

#[test]
fn rmac_hand_computed_2x2() {
    // Locals (0,0)=(1,0), (0,1)=(0,0), (1,0)=(0,0), (1,1)=(0,1). Regions of a 2×2 map:
    // whole map (twice: v and l=1), 4 single cells (l=2), and rows {0,0,1} × cols
    // {0,0,1} (l=3), which counts cell (0,0) 4 times and (1,1) once. Zero cells add 0.
    // v = 2·(1,1)/√2 + (1,1) + (4,1) = (5+√2, 2+√2).
    let map = FeatureMap::new(2, 2, 2, vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]).unwrap();
    let s = std::f64::consts::SQRT_2;
    assert_close(
        &rmac(&map, L2Mode::None),
        &unit(vec![5.0 + s, 2.0 + s]),
        1e-5,
    );
}
