//! `min(max(x, lo), hi)` (ONNX Clip, ReLU6, ReLU with `hi = ∞`) as one candle operation.
//! candle's `clamp` is a maximum and a minimum whose backward passes build equality masks
//! and full-size gradients for the bounds (about twenty passes over the tensor); this is
//! one pass forward and one back. The gradient follows PyTorch's hardtanh / ReLU: the
//! output's gradient where `lo < x < hi`, zero elsewhere.

use candle_core::{
    backend::BackendStorage, CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape,
    Tensor, WithDType,
};
use rayon::prelude::*;

use super::contiguous;

/// The operation's name in errors.
const OP: &str = "clamp";

/// Elements per parallel chunk.
const CHUNK: usize = 1 << 14;

/// `x` clamped to `lo..=hi` (ONNX Clip, ReLU), differentiable.
pub fn clamp(x: &Tensor, lo: f32, hi: f32) -> Result<Tensor> {
    x.contiguous()?.apply_op1(Clip { lo, hi })
}

#[derive(Debug, Clone, Copy)]
struct Clip {
    lo: f32,
    hi: f32,
}

/// The backward pass: `(grad, x) → grad · [lo < x < hi]`.
struct ClipGrad(Clip);

impl Clip {
    fn forward<T: WithDType>(&self, x: &[T]) -> Vec<T> {
        let (lo, hi) = (T::from_f64(self.lo.into()), T::from_f64(self.hi.into()));
        let mut y = x.to_vec();
        y.par_chunks_mut(CHUNK).for_each(|c| {
            for v in c {
                *v = if *v < lo {
                    lo
                } else if *v > hi {
                    hi
                } else {
                    *v
                };
            }
        });
        y
    }

    fn backward<T: WithDType>(&self, grad: &[T], x: &[T]) -> Vec<T> {
        let (lo, hi) = (T::from_f64(self.lo.into()), T::from_f64(self.hi.into()));
        let mut g = grad.to_vec();
        g.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(g, x)| {
                for (g, &x) in g.iter_mut().zip(x) {
                    if !(x > lo && x < hi) {
                        *g = T::from_f64(0.0);
                    }
                }
            });
        g
    }
}

impl CustomOp1 for Clip {
    fn name(&self) -> &'static str {
        "clamp"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let out = match s.dtype() {
            DType::F32 => CpuStorage::F32(self.forward(contiguous::<f32>(s, l, OP)?)),
            DType::F64 => CpuStorage::F64(self.forward(contiguous::<f64>(s, l, OP)?)),
            d => candle_core::bail!("clamp: unsupported dtype {d:?}"),
        };
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            grad.contiguous()?.apply_op2_no_bwd(x, &ClipGrad(*self))?,
        ))
    }
}

impl CustomOp2 for ClipGrad {
    fn name(&self) -> &'static str {
        "clamp-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        if l1.shape() != l2.shape() {
            candle_core::bail!("clamp: gradient {:?} for input {:?}", l1.dims(), l2.dims());
        }
        let out = match (s1.dtype(), s2.dtype()) {
            (DType::F32, DType::F32) => CpuStorage::F32(
                self.0
                    .backward(contiguous(s1, l1, OP)?, contiguous(s2, l2, OP)?),
            ),
            (DType::F64, DType::F64) => CpuStorage::F64(
                self.0
                    .backward(contiguous(s1, l1, OP)?, contiguous(s2, l2, OP)?),
            ),
            (a, b) => candle_core::bail!("clamp: unsupported dtypes {a:?}, {b:?}"),
        };
        Ok((out, l1.shape().clone()))
    }
}
