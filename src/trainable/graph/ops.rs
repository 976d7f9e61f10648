//! The small differentiable operations the trainable layers are made of, on candle tensors,
//! each written to give what the service's forward code computes.

use candle_core::{Result, Tensor, D};

/// Squared-norm floor: `sqrt(s + NORM_EPS²)` stands for `max(sqrt(s), NORM_EPS)`; the two
/// agree to rounding, and the first has a finite gradient at zero (a ReLU map can have an
/// all-zero location, where `max(sqrt(0), ε)` would back-propagate 0·∞).
const NORM_EPS_SQ: f64 = (crate::trainable::NORM_EPS as f64) * (crate::trainable::NORM_EPS as f64);

/// L2-normalises `x` along `dim` (F.normalize).
pub fn l2_normalize(x: &Tensor, dim: usize) -> Result<Tensor> {
    let norm = x
        .sqr()?
        .sum_keepdim(dim)?
        .affine(1.0, NORM_EPS_SQ)?
        .sqrt()?;
    x.broadcast_div(&norm)
}

/// Softmax along `dim`, the maximum subtracted (and held constant) for stability.
pub fn softmax(x: &Tensor, dim: usize) -> Result<Tensor> {
    let top = x.max_keepdim(dim)?.detach();
    let e = x.broadcast_sub(&top)?.exp()?;
    e.broadcast_div(&e.sum_keepdim(dim)?)
}

/// `x · wᵀ + b` for a batch of rows `x` (N×in), `w` out×in, `b` out (nn.Linear).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let y = x.matmul(&w.t()?)?;
    match b {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

/// nn.LayerNorm over the last dimension (biased variance, `eps` inside the root).
pub fn layer_norm(x: &Tensor, gamma: &Tensor, beta: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let centred = x.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    centred
        .broadcast_div(&var.affine(1.0, eps)?.sqrt()?)?
        .broadcast_mul(gamma)?
        .broadcast_add(beta)
}

/// `x^p` elementwise for a one-element tensor `p` (trainable): `exp(p · ln x)`, `x > 0`.
pub fn pow(x: &Tensor, p: &Tensor) -> Result<Tensor> {
    x.log()?.broadcast_mul(p)?.exp()
}

/// A constant tensor from row-major values.
pub fn constant(values: &[f32], shape: &[usize]) -> Result<Tensor> {
    Tensor::from_slice(values, shape, &candle_core::Device::Cpu)
}

/// Multi-head scaled dot-product attention of projected queries `q` (B×Tq×D) over keys `k`
/// and values `v` (B×Tk×D), `heads` heads side by side: B×Tq×D (before any out projection).
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, heads: usize) -> Result<Tensor> {
    let (b, tq, d) = q.dims3()?;
    let tk = k.dim(1)?;
    let dh = d / heads;
    let split = |x: &Tensor, t: usize| -> Result<Tensor> {
        x.reshape((b, t, heads, dh))?.transpose(1, 2)?.contiguous()
    };
    let (q, k, v) = (split(q, tq)?, split(k, tk)?, split(v, tk)?);
    let logits = q
        .matmul(&k.transpose(2, 3)?.contiguous()?)?
        .affine(1.0 / (dh as f64).sqrt(), 0.0)?;
    softmax(&logits, 3)?
        .matmul(&v)?
        .transpose(1, 2)?
        .contiguous()?
        .reshape((b, tq, d))
}
