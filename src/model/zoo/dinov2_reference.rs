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

/// The state dict's tensors under `pre`, as f64, and the layers written over them.
struct Weights<'a> {
    sd: &'a StateDict,
    pre: &'a str,
    d: usize,
}

impl Weights<'_> {
    fn g(&self, k: &str) -> Vec<f64> {
        self.sd[&format!("{}{k}", self.pre)]
            .data
            .iter()
            .map(|&v| v as f64)
            .collect()
    }

    /// Layer norm `k` (eps 1e-6) of one token.
    fn ln(&self, t: &[f64], k: &str) -> Vec<f64> {
        let d = self.d;
        let (w, b) = (self.g(&format!("{k}.weight")), self.g(&format!("{k}.bias")));
        let mean = t.iter().sum::<f64>() / d as f64;
        let var = t.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / d as f64;
        (0..d)
            .map(|i| (t[i] - mean) / (var + 1e-6).sqrt() * w[i] + b[i])
            .collect()
    }
}

/// `w · t + b` for a row-major `w`.
fn lin(t: &[f64], w: &[f64], b: &[f64]) -> Vec<f64> {
    let inp = t.len();
    (0..b.len())
        .map(|o| b[o] + (0..inp).map(|i| w[o * inp + i] * t[i]).sum::<f64>())
        .collect()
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
    let (d, (gh, gw)) = (e.dim, (SIZE.0 / 14, SIZE.1 / 14));
    let w = Weights { sd, pre, d };
    let mut toks = prepare_tokens(&w, arch, x, (gh, gw));
    for blk in 0..e.blocks {
        attention(&w, &mut toks, blk, e.heads);
        mlp(&w, &mut toks, blk, arch.swiglu());
    }
    if norm {
        toks = toks.iter().map(|t| w.ln(t, "norm")).collect();
    }
    let first = 1 + arch.register_count();
    let mut map = vec![0.0; d * gh * gw];
    for (p, t) in toks[first..].iter().enumerate() {
        (0..d).for_each(|c| map[c * gh * gw + p] = t[c]);
    }
    (map, toks[0].clone())
}

/// `prepare_tokens`: the class token and the 14×14 patch embeddings with the position
/// embedding added, then the registers inserted after the class token.
fn prepare_tokens(
    w: &Weights,
    arch: DinoArch,
    x: &[f32],
    (gh, gw): (usize, usize),
) -> Vec<Vec<f64>> {
    let d = w.d;
    let (pw, pb) = (w.g("patch_embed.proj.weight"), w.g("patch_embed.proj.bias"));
    let mut toks = vec![w.g("cls_token")];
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
    let pos = w.sd[&format!("{}pos_embed", w.pre)].data.clone();
    let pos = crate::model::zoo::dinov2_pos::resize_pos_embed(&pos, M, d, (gh, gw)).unwrap();
    for (i, t) in toks.iter_mut().enumerate() {
        t.iter_mut()
            .zip(&pos[i * d..])
            .for_each(|(v, &p)| *v += p as f64);
    }
    if arch.registers {
        let r = w.g("register_tokens");
        for j in (0..REGISTERS).rev() {
            toks.insert(1, r[j * d..(j + 1) * d].to_vec());
        }
    }
    toks
}

/// Block `blk`'s attention branch, added in place with its LayerScale `ls1`.
fn attention(w: &Weights, toks: &mut [Vec<f64>], blk: usize, heads: usize) {
    let (d, dh) = (w.d, w.d / heads);
    let k = |s: &str| format!("blocks.{blk}.{s}");
    let (qw, qb) = (w.g(&k("attn.qkv.weight")), w.g(&k("attn.qkv.bias")));
    let qkv: Vec<Vec<f64>> = toks
        .iter()
        .map(|t| lin(&w.ln(t, &k("norm1")), &qw, &qb))
        .collect();
    let (ow, ob, g1) = (
        w.g(&k("attn.proj.weight")),
        w.g(&k("attn.proj.bias")),
        w.g(&k("ls1.gamma")),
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
                let p = (sj - mx).exp() / z;
                for c in 0..dh {
                    o[h * dh + c] += p * kv[2 * d + h * dh + c];
                }
            }
        }
        let a = lin(&o, &ow, &ob);
        t.iter_mut()
            .zip(a.iter().zip(&g1))
            .for_each(|(v, (a, g))| *v += a * g);
    }
}

/// Block `blk`'s MLP branch (GELU, or SwiGLU for ViT-g), added in place with its
/// LayerScale `ls2`.
fn mlp(w: &Weights, toks: &mut [Vec<f64>], blk: usize, swiglu: bool) {
    let k = |s: &str| format!("blocks.{blk}.{s}");
    let g2 = w.g(&k("ls2.gamma"));
    for t in toks.iter_mut() {
        let h = w.ln(t, &k("norm2"));
        let f = if swiglu {
            let x12 = lin(&h, &w.g(&k("mlp.w12.weight")), &w.g(&k("mlp.w12.bias")));
            let hid = x12.len() / 2;
            let s: Vec<f64> = (0..hid)
                .map(|i| x12[i] / (1.0 + (-x12[i]).exp()) * x12[hid + i])
                .collect();
            lin(&s, &w.g(&k("mlp.w3.weight")), &w.g(&k("mlp.w3.bias")))
        } else {
            let a = lin(&h, &w.g(&k("mlp.fc1.weight")), &w.g(&k("mlp.fc1.bias")));
            let a: Vec<f64> = a
                .iter()
                .map(|v| v * (1.0 + erf(v / 2f64.sqrt())) / 2.0)
                .collect();
            lin(&a, &w.g(&k("mlp.fc2.weight")), &w.g(&k("mlp.fc2.bias")))
        };
        t.iter_mut()
            .zip(f.iter().zip(&g2))
            .for_each(|(v, (f, g))| *v += f * g);
    }
}
