//! A per-channel bias added to a channels-last tensor (…×C), as one candle operation.
//! candle's broadcast add gets the bias's gradient from a strided sum over every leading
//! dimension, on one thread (a fifth of a fine-tuning step); this sums rows in parallel.

use candle_core::{
    backend::BackendStorage, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType,
};
use rayon::prelude::*;

use super::contiguous;

/// The operation's name in errors.
const OP: &str = "bias";

/// Rows summed per parallel task.
const ROWS: usize = 256;

/// `x + bias` with `bias` (C) along `x`'s last dimension, differentiable in both.
pub fn bias_add(x: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let c = x.dims().last().copied().unwrap_or(0);
    if c == 0 || bias.dims() != [c] {
        candle_core::bail!(
            "bias {:?} for a tensor of {:?} (channels last)",
            bias.dims(),
            x.dims()
        );
    }
    x.contiguous()?.apply_op2(&bias.contiguous()?, BiasAdd)
}

struct BiasAdd;

/// The bias's gradient: the column sums of a (…×C) gradient.
struct ColumnSums;

fn add<T: WithDType>(x: &[T], b: &[T]) -> Vec<T> {
    let c = b.len();
    let mut y = x.to_vec();
    y.par_chunks_mut(c * ROWS).for_each(|rows| {
        for row in rows.chunks_mut(c) {
            for (v, &b) in row.iter_mut().zip(b) {
                *v += b;
            }
        }
    });
    y
}

fn column_sums<T: WithDType>(g: &[T], c: usize) -> Vec<T> {
    let zero = || vec![T::from_f64(0.0); c];
    g.par_chunks(c * ROWS)
        .map(|rows| {
            let mut s = zero();
            for row in rows.chunks(c) {
                for (s, &v) in s.iter_mut().zip(row) {
                    *s += v;
                }
            }
            s
        })
        .reduce(zero, |mut a, b| {
            for (a, b) in a.iter_mut().zip(b) {
                *a += b;
            }
            a
        })
}

impl CustomOp2 for BiasAdd {
    fn name(&self) -> &'static str {
        "bias-add"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let out = match (s1.dtype(), s2.dtype()) {
            (DType::F32, DType::F32) => {
                CpuStorage::F32(add(contiguous(s1, l1, OP)?, contiguous(s2, l2, OP)?))
            }
            (DType::F64, DType::F64) => {
                CpuStorage::F64(add(contiguous(s1, l1, OP)?, contiguous(s2, l2, OP)?))
            }
            (a, b) => candle_core::bail!("bias: unsupported dtypes {a:?}, {b:?}"),
        };
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        _x: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        let db = grad.apply_op2_no_bwd(bias, &ColumnSums)?;
        Ok((Some(grad), Some(db)))
    }
}

impl CustomOp2 for ColumnSums {
    fn name(&self) -> &'static str {
        "bias-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        _s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let c = l2.shape().elem_count();
        let out = match s1.dtype() {
            DType::F32 => CpuStorage::F32(column_sums(contiguous(s1, l1, OP)?, c)),
            DType::F64 => CpuStorage::F64(column_sums(contiguous(s1, l1, OP)?, c)),
            d => candle_core::bail!("bias: unsupported dtype {d:?}"),
        };
        Ok((out, l2.shape().clone()))
    }
}
