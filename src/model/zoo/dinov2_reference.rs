//! DINOv2's `forward_features` written out in f64 over a state dict (`prepare_tokens`, the
//! blocks, the final norm), for the tract comparison of [`super`].

use super::*;

/// erf with a fractional error below 1.2e-7 (Numerical Recipes' Chebyshev fit of erfc).
fn erf(x: f64) -> f64 {
    let z = x.abs();
    let t = 1.0 / (1.0 + 0.5 * z);
    let c = [
        -1.26551223,
        1.00002368,
        0.37409196,
        0.09678418,
        -0.18628806,
        0.27886807,
        -1.13520398,
        1.48851587,
        -0.82215223,
        0.17087277,
    ];
    let poly = c.iter().rev().fold(0.0, |a, &k| a * t + k);
    let erfc = t * (-z * z + poly).exp();
    if x >= 0.0 {
        1.0 - erfc
    } else {
        erfc - 1.0
    }
}

/// The f64 forward pass: `(patch map D×gh×gw, class token D)`.
pub(super) fn reference(
    sd: &StateDict,
    pre: &str,
    arch: DinoArch,
    x: &[f32],
    norm: bool,
) -> (Vec<f64>, Vec<f64>) {
    let e = geometry(arch);
    let g = |k: &str| -> Vec<f64> {
        sd[&format!("{pre}{k}")]
            .data
            .iter()
            .map(|&v| v as f64)
            .collect()
    };
    let (d, (gh, gw)) = (e.dim, (SIZE.0 / 14, SIZE.1 / 14));
    let lin = |t: &[f64], w: &[f64], b: &[f64]| -> Vec<f64> {
        let inp = t.len();
        (0..b.len())
            .map(|o| b[o] + (0..inp).map(|i| w[o * inp + i] * t[i]).sum::<f64>())
            .collect()
    };
    let ln = |t: &[f64], k: &str| -> Vec<f64> {
        let (w, b) = (g(&format!("{k}.weight")), g(&format!("{k}.bias")));
        let mean = t.iter().sum::<f64>() / d as f64;
        let var = t.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
        (0..d)
            .map(|i| (t[i] - mean) / (var + 1e-6).sqrt() * w[i] + b[i])
            .collect()
    };
    let (pw, pb) = (g("patch_embed.proj.weight"), g("patch_embed.proj.bias"));
    let mut toks = vec![g("cls_token")];
    for py in 0..gh {
        for px in 0..gw {
            toks.push(
                (0..d)
                    .map(|o| {
                        let mut s = pb[o];
                        for c in 0..3 {
                            for ky in 0..14 {
                                for kx in 0..14 {
                                    let xi = (c * SIZE.0 + py * 14 + ky) * SIZE.1 + px * 14 + kx;
                                    s += pw[((o * 3 + c) * 14 + ky) * 14 + kx] * x[xi] as f64;
                                }
                            }
                        }
                        s
                    })
                    .collect(),
            );
        }
    }
    // Position embedding: the class token's as it is, the grid through PyTorch's bicubic
    // (the direct form is checked against dinov2_pos in its own tests; here the f32 one).
    let pos = sd[&format!("{pre}pos_embed")].data.clone();
    let pos = crate::model::zoo::dinov2_pos::resize_pos_embed(&pos, M, d, (gh, gw)).unwrap();
    for (i, t) in toks.iter_mut().enumerate() {
        t.iter_mut()
            .zip(&pos[i * d..])
            .for_each(|(v, &p)| *v += p as f64);
    }
    if arch.registers {
        let r = g("register_tokens");
        for j in (0..REGISTERS).rev() {
            toks.insert(1, r[j * d..(j + 1) * d].to_vec());
        }
    }
    let (heads, dh) = (e.heads, d / e.heads);
    for blk in 0..e.blocks {
        let k = |s: &str| format!("blocks.{blk}.{s}");
        let (qw, qb) = (g(&k("attn.qkv.weight")), g(&k("attn.qkv.bias")));
        let qkv: Vec<Vec<f64>> = toks
            .iter()
            .map(|t| lin(&ln(t, &k("norm1")), &qw, &qb))
            .collect();
        let (ow, ob, g1) = (
            g(&k("attn.proj.weight")),
            g(&k("attn.proj.bias")),
            g(&k("ls1.gamma")),
        );
        let n = toks.len();
        for (i, t) in toks.iter_mut().enumerate() {
            let mut o = vec![0.0; d];
            for h in 0..heads {
                let q = &qkv[i][h * dh..(h + 1) * dh];
                let s: Vec<f64> = (0..n)
                    .map(|j| {
                        let kk = &qkv[j][d + h * dh..d + (h + 1) * dh];
                        q.iter().zip(kk).map(|(a, b)| a * b).sum::<f64>() / (dh as f64).sqrt()
                    })
                    .collect();
                let mx = s.iter().cloned().fold(f64::MIN, f64::max);
                let z: f64 = s.iter().map(|v| (v - mx).exp()).sum();
                for (sj, kv) in s.iter().zip(&qkv) {
                    let w = (sj - mx).exp() / z;
                    for c in 0..dh {
                        o[h * dh + c] += w * kv[2 * d + h * dh + c];
                    }
                }
            }
            let a = lin(&o, &ow, &ob);
            t.iter_mut()
                .zip(a.iter().zip(&g1))
                .for_each(|(v, (a, g))| *v += a * g);
        }
        let g2 = g(&k("ls2.gamma"));
        for t in toks.iter_mut() {
            let h = ln(t, &k("norm2"));
            let f = if arch.swiglu() {
                let x12 = lin(&h, &g(&k("mlp.w12.weight")), &g(&k("mlp.w12.bias")));
                let hid = x12.len() / 2;
                let s: Vec<f64> = (0..hid)
                    .map(|i| x12[i] / (1.0 + (-x12[i]).exp()) * x12[hid + i])
                    .collect();
                lin(&s, &g(&k("mlp.w3.weight")), &g(&k("mlp.w3.bias")))
            } else {
                let a = lin(&h, &g(&k("mlp.fc1.weight")), &g(&k("mlp.fc1.bias")));
                let a: Vec<f64> = a
                    .iter()
                    .map(|v| v * (1.0 + erf(v / 2f64.sqrt())) / 2.0)
                    .collect();
                lin(&a, &g(&k("mlp.fc2.weight")), &g(&k("mlp.fc2.bias")))
            };
            t.iter_mut()
                .zip(f.iter().zip(&g2))
                .for_each(|(v, (f, g))| *v += f * g);
        }
    }
    if norm {
        toks = toks.iter().map(|t| ln(t, "norm")).collect();
    }
    let first = 1 + arch.register_count();
    let mut map = vec![0.0; d * gh * gw];
    for (p, t) in toks[first..].iter().enumerate() {
        (0..d).for_each(|c| map[c * gh * gw + p] = t[c]);
    }
    (map, toks[0].clone())
}
