//! CRN and RRM imported from deep-visual-geo-localization-benchmark checkpoints
//! (tests/fixtures/train/make_head_checkpoints.py) against the benchmark's forward pass,
//! written out here in f64 independently of vgloc's code.

use std::path::Path;
use vgloc::model::pth::{load_pth, StateDict};
use vgloc::model::FeatureMap;
use vgloc::rng::Rng;
use vgloc::train::import::head_from_state_dict;

fn fixture(name: &str) -> StateDict {
    load_pth(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures/train")
            .join(name),
    )
    .unwrap()
}

fn values(sd: &StateDict, key: &str) -> Vec<f64> {
    sd[key].data.iter().map(|&v| f64::from(v)).collect()
}

fn unit(v: Vec<f64>) -> Vec<f64> {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    v.into_iter().map(|x| x / n).collect()
}

fn map(c: usize, h: usize, w: usize, seed: u64) -> FeatureMap {
    let mut rng = Rng::new(seed);
    let data = (0..c * h * w).map(|_| rng.range_f32(0.0, 1.0)).collect();
    FeatureMap::new(c, h, w, data).unwrap()
}

fn close(got: &[f32], want: &[f64]) {
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(want) {
        assert!((f64::from(*g) - w).abs() < 1e-5, "{got:?} vs {want:?}");
    }
}

/// `nn.Conv2d(padding=k/2)` on a C×H×W map (channel-major).
fn conv(x: &[f64], c: usize, h: usize, w: usize, wt: &[f64], b: &[f64], k: usize) -> Vec<f64> {
    let out = b.len();
    let r = (k / 2) as isize;
    let mut y = vec![0.0; out * h * w];
    for o in 0..out {
        for i in 0..h as isize {
            for j in 0..w as isize {
                let mut s = b[o];
                for ch in 0..c {
                    for di in 0..k as isize {
                        for dj in 0..k as isize {
                            let (ii, jj) = (i + di - r, j + dj - r);
                            if ii >= 0 && jj >= 0 && ii < h as isize && jj < w as isize {
                                let xv = x[(ch * h + ii as usize) * w + jj as usize];
                                let wv = wt[((o * c + ch) * k + di as usize) * k + dj as usize];
                                s += xv * wv;
                            }
                        }
                    }
                }
                y[(o * h + i as usize) * w + j as usize] = s;
            }
        }
    }
    y
}

#[test]
fn an_imported_crn_gives_the_benchmarks_forward() {
    let sd = fixture("dvgb_crn.pth");
    let head = head_from_state_dict(&sd).unwrap().expect("a head");
    assert_eq!(head.label(), "crn(k=3)");
    let p = |k: &str| values(&sd, &format!("model_state_dict.aggregation.{k}"));
    let (k, c, h, w) = (3usize, 4usize, 4usize, 6usize);
    let m = map(c, h, w, 3);
    // F.normalize over channels.
    let mut x: Vec<f64> = m.data.iter().map(|&v| f64::from(v)).collect();
    for l in 0..h * w {
        let n = (0..c)
            .map(|ch| x[ch * h * w + l].powi(2))
            .sum::<f64>()
            .sqrt();
        (0..c).for_each(|ch| x[ch * h * w + l] /= n);
    }
    // AvgPool2d(3, stride 2, ceil_mode): 4×6 → 2×3, windows clipped at the border.
    let (ph, pw) = (2, 3);
    let mut pooled = vec![0.0; c * ph * pw];
    for ch in 0..c {
        for i in 0..ph {
            for j in 0..pw {
                let rows = 2 * i..(2 * i + 3).min(h);
                let cols = 2 * j..(2 * j + 3).min(w);
                let n = (rows.len() * cols.len()) as f64;
                let s: f64 = rows
                    .flat_map(|r| cols.clone().map(move |q| (r, q)))
                    .map(|(r, q)| x[(ch * h + r) * w + q])
                    .sum();
                pooled[(ch * ph + i) * pw + j] = s / n;
            }
        }
    }
    let mut g = Vec::new();
    for kk in [3, 5, 7] {
        let name = format!("crn.filter_{kk}_{kk}");
        g.extend(conv(
            &pooled,
            c,
            ph,
            pw,
            &p(&format!("{name}.weight")),
            &p(&format!("{name}.bias")),
            kk,
        ));
    }
    g.iter_mut().for_each(|v| *v = v.max(0.0));
    let acc = conv(
        &g,
        84,
        ph,
        pw,
        &p("crn.acc_w.weight"),
        &p("crn.acc_w.bias"),
        1,
    );
    let small: Vec<f64> = acc.iter().map(|v| v.max(0.0)).collect();
    // F.interpolate(scale_factor=2, mode="bilinear"), align_corners=False.
    let src = |o: usize, n_in: usize| {
        let s = ((o as f64 + 0.5) / 2.0 - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(n_in - 1);
        (i0, (i0 + 1).min(n_in - 1), s - i0 as f64)
    };
    let mut mask = vec![0.0; h * w];
    for i in 0..h {
        let (a0, a1, ta) = src(i, ph);
        for j in 0..w {
            let (b0, b1, tb) = src(j, pw);
            let at = |r: usize, q: usize| small[r * pw + q];
            mask[i * w + j] = (1.0 - ta) * ((1.0 - tb) * at(a0, b0) + tb * at(a0, b1))
                + ta * ((1.0 - tb) * at(a1, b0) + tb * at(a1, b1));
        }
    }
    let (cent, assign) = (p("centroids"), p("conv.weight"));
    let mut vlad = vec![0.0; k * c];
    for l in 0..h * w {
        let xl: Vec<f64> = (0..c).map(|ch| x[ch * h * w + l]).collect();
        let logits: Vec<f64> = (0..k)
            .map(|j| (0..c).map(|i| assign[j * c + i] * xl[i]).sum())
            .collect();
        let z: f64 = logits.iter().map(|v| v.exp()).sum();
        for j in 0..k {
            let a = logits[j].exp() / z * mask[l];
            for i in 0..c {
                vlad[j * c + i] += a * (xl[i] - cent[j * c + i]);
            }
        }
    }
    let want = unit(vlad.chunks(c).flat_map(|r| unit(r.to_vec())).collect());
    close(&head.aggregate(&m).unwrap(), &want);
    assert!(
        mask.iter().any(|&v| v > 0.0),
        "the mask is all zero: a weak test"
    );
}

#[test]
fn an_imported_rrm_gives_the_benchmarks_forward() {
    let sd = fixture("dvgb_rrm.pth");
    let head = head_from_state_dict(&sd).unwrap().expect("a head");
    assert_eq!(head.label(), "rrm");
    let p = |k: &str| values(&sd, &format!("model_state_dict.aggregation.{k}"));
    let c = 4;
    let m = map(c, 3, 5, 4);
    let hw = 15.0;
    let gap: Vec<f64> = m
        .data
        .chunks(15)
        .map(|pl| pl.iter().map(|&v| f64::from(v)).sum::<f64>() / hw)
        .collect();
    let ln = |x: &[f64], name: &str| -> Vec<f64> {
        let mean = x.iter().sum::<f64>() / c as f64;
        let var = x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / c as f64;
        let (g, b) = (p(&format!("{name}.weight")), p(&format!("{name}.bias")));
        (0..c)
            .map(|i| (x[i] - mean) / (var + 1e-5).sqrt() * g[i] + b[i])
            .collect()
    };
    let fc = |x: &[f64], name: &str| -> Vec<f64> {
        let (wt, b) = (p(&format!("{name}.weight")), p(&format!("{name}.bias")));
        (0..c)
            .map(|o| b[o] + (0..c).map(|i| wt[o * c + i] * x[i]).sum::<f64>())
            .collect()
    };
    let x = ln(&gap, "ln1");
    let hidden: Vec<f64> = fc(&x, "fc1").into_iter().map(|v| v.max(0.0)).collect();
    let out: Vec<f64> = fc(&hidden, "fc2")
        .iter()
        .zip(&x)
        .map(|(a, b)| a + b)
        .collect();
    close(&head.aggregate(&m).unwrap(), &unit(ln(&out, "ln2")));
}
