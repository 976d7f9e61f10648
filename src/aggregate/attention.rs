//! Multi-head attention as `torch.nn.MultiheadAttention` computes it (no mask, no dropout):
//! queries, keys and values projected by the three D×D blocks of one packed `in_proj`
//! (queries first), scaled dot products per head, softmax over the keys, the heads
//! concatenated and projected by `out_proj`. BoQ's encoder, self- and cross-attention use
//! it by PyTorch's names; the sequence transformer shares its core
//! ([`scaled_dot_product`]).

use anyhow::{ensure, Result};
use faer::MatRef;
use serde::{Deserialize, Serialize};

use super::{matmul, matmul_abt, Linear};
use crate::rng::Rng;
use crate::trainable::Param;

/// Attention of `tq` query rows over `tk` key/value rows, all already projected (row-major,
/// `d` wide, `heads` heads of `d / heads` each): softmax(q kᵀ / √dh) v per head, the heads
/// side by side, `tq × d`.
pub fn scaled_dot_product(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    (tq, tk, d): (usize, usize, usize),
    heads: usize,
) -> Vec<f32> {
    let dh = d / heads;
    let scale = 1.0 / (dh as f32).sqrt();
    let mut ctx = vec![0.0f32; tq * d];
    let head_of = |x: &[f32], h: usize| -> Vec<f32> {
        (x.chunks_exact(d))
            .flat_map(|row| row[h * dh..(h + 1) * dh].iter().copied())
            .collect()
    };
    for h in 0..heads {
        let (qh, kh, vh) = (head_of(q, h), head_of(k, h), head_of(v, h));
        let mut w = matmul_abt(&qh, tq, dh, &kh, tk);
        for row in w.chunks_exact_mut(tk) {
            let top = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x * scale));
            let mut total = 0.0;
            for x in row.iter_mut() {
                *x = (*x * scale - top).exp();
                total += *x;
            }
            row.iter_mut().for_each(|x| *x /= total);
        }
        let out = matmul(
            MatRef::from_row_major_slice(&w, tq, tk),
            MatRef::from_row_major_slice(&vh, tk, dh),
        );
        for (dst, src) in ctx.chunks_exact_mut(d).zip(out.chunks_exact(dh)) {
            dst[h * dh..(h + 1) * dh].copy_from_slice(src);
        }
    }
    ctx
}

/// `nn.MultiheadAttention(d, heads)` with its biases.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultiheadAttention {
    /// Heads (dividing the width).
    pub heads: usize,
    /// `in_proj_weight` / `in_proj_bias`: D → 3D, queries, keys, values.
    pub in_proj: Linear,
    /// `out_proj`: D → D.
    pub out_proj: Linear,
}

impl MultiheadAttention {
    /// PyTorch's initialisation: Xavier-uniform `in_proj`, the out projection as nn.Linear's
    /// weights, both biases zero.
    pub fn new(d: usize, heads: usize, seed: u64) -> Result<MultiheadAttention> {
        ensure!(
            heads >= 1 && d.is_multiple_of(heads),
            "{heads} attention heads do not divide the width {d}"
        );
        let mut in_proj = Linear::init(d, 3 * d, seed)?;
        let bound = (6.0 / (4 * d) as f32).sqrt();
        let mut rng = Rng::new(seed.wrapping_add(1));
        (in_proj.weight.iter_mut()).for_each(|w| *w = rng.range_f32(-bound, bound));
        in_proj.bias.iter_mut().for_each(|b| *b = 0.0);
        let mut out_proj = Linear::init(d, d, seed.wrapping_add(2))?;
        out_proj.bias.iter_mut().for_each(|b| *b = 0.0);
        Ok(MultiheadAttention {
            heads,
            in_proj,
            out_proj,
        })
    }

    /// The width D.
    pub fn dim(&self) -> usize {
        self.out_proj.out_dim
    }

    /// Checks the weights' shapes against the width and heads.
    pub fn check(&self) -> Result<()> {
        let d = self.dim();
        ensure!(
            self.heads >= 1 && d.is_multiple_of(self.heads),
            "{} attention heads do not divide the width {d}",
            self.heads
        );
        ensure!(
            (self.in_proj.in_dim, self.in_proj.out_dim) == (d, 3 * d),
            "in_proj is {}→{}, expected {d}→{}",
            self.in_proj.in_dim,
            self.in_proj.out_dim,
            3 * d
        );
        self.in_proj.check(d)?;
        self.out_proj.check(d)
    }

    /// Block `part` (0 queries, 1 keys, 2 values) of `in_proj` on `rows` rows of `x`.
    fn project(&self, part: usize, x: &[f32], rows: usize) -> Vec<f32> {
        let d = self.dim();
        let w = &self.in_proj.weight[part * d * d..(part + 1) * d * d];
        let b = &self.in_proj.bias[part * d..(part + 1) * d];
        let mut y = matmul_abt(x, rows, d, w, d);
        for row in y.chunks_exact_mut(d) {
            row.iter_mut().zip(b).for_each(|(v, b)| *v += b);
        }
        y
    }

    /// The attention of `tq` rows of `q` over `tk` rows of `kv` (`tq × D`).
    pub fn forward(&self, q: &[f32], tq: usize, kv: &[f32], tk: usize) -> Vec<f32> {
        let d = self.dim();
        let (pq, pk, pv) = (
            self.project(0, q, tq),
            self.project(1, kv, tk),
            self.project(2, kv, tk),
        );
        let ctx = scaled_dot_product(&pq, &pk, &pv, (tq, tk, d), self.heads);
        self.out_proj.apply_rows(&ctx, tq)
    }

    /// Its parameters under `prefix` as PyTorch names them.
    pub fn params(&self, prefix: &str) -> Vec<Param<'_>> {
        let d = self.dim();
        vec![
            Param::new(
                format!("{prefix}.in_proj_weight"),
                &[3 * d, d],
                &self.in_proj.weight,
            ),
            Param::new(
                format!("{prefix}.in_proj_bias"),
                &[3 * d],
                &self.in_proj.bias,
            ),
            Param::new(
                format!("{prefix}.out_proj.weight"),
                &[d, d],
                &self.out_proj.weight,
            ),
            Param::new(format!("{prefix}.out_proj.bias"), &[d], &self.out_proj.bias),
        ]
    }

    /// The same, mutably.
    pub fn params_mut(&mut self) -> Vec<&mut [f32]> {
        vec![
            &mut self.in_proj.weight,
            &mut self.in_proj.bias,
            &mut self.out_proj.weight,
            &mut self.out_proj.bias,
        ]
    }

    /// Its graph over `vars`' `prefix.*` for `q` (B×Tq×D) over `kv` (B×Tk×D).
    #[cfg(feature = "train")]
    pub fn graph(
        &self,
        vars: &crate::trainable::graph::Vars,
        prefix: &str,
        q: &candle_core::Tensor,
        kv: &candle_core::Tensor,
    ) -> Result<candle_core::Tensor> {
        let d = self.dim();
        let w = vars.get(&format!("{prefix}.in_proj_weight"))?;
        let b = vars.get(&format!("{prefix}.in_proj_bias"))?;
        let project = |x: &candle_core::Tensor, part: usize| -> Result<candle_core::Tensor> {
            let wp = w.narrow(0, part * d, d)?;
            let bp = b.narrow(0, part * d, d)?;
            Ok(x.broadcast_matmul(&wp.t()?)?.broadcast_add(&bp)?)
        };
        let ctx = crate::trainable::graph::ops::attention(
            &project(q, 0)?,
            &project(kv, 1)?,
            &project(kv, 2)?,
            self.heads,
        )?;
        vars.linear(&ctx, &format!("{prefix}.out_proj"))
    }
}
