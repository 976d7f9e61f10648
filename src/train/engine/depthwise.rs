//! Depthwise convolution as a candle operation. candle 0.11 has no depthwise kernel: its
//! grouped convolution runs one convolution per channel, and a sum of 25 shifted copies
//! spends its time allocating and broadcasting. This is the primitive candle lacks, like
//! its own convolutions: a forward kernel, and a backward pass made of two more kernels of
//! the same loops (the input's gradient scatters each output's gradient back through the
//! taps; the weight's correlates it with the input). The engine's tests check both against
//! central finite differences. It works channels-last (B×H×W×C), the layout the engine's
//! tails run in, so its inner loops run over contiguous channels.

use candle_core::{
    backend::BackendStorage, CpuStorage, CustomOp2, DType, Error, Layout, Result, Shape, Tensor,
    WithDType,
};
use rayon::prelude::*;
use std::ops::{AddAssign, Mul};

/// Kernel height and width, and stride.
#[derive(Debug, Clone, Copy)]
struct Window {
    kh: usize,
    kw: usize,
    stride: usize,
}

impl Window {
    /// Output rows or columns of an input side `n` (only the ones a window fits).
    fn out(&self, n: usize, k: usize) -> usize {
        (n - k) / self.stride + 1
    }

    /// The input row (or column) an output's tap `d` reads.
    fn at(&self, out: usize, d: usize) -> usize {
        out * self.stride + d
    }
}

/// Which of the three loops.
#[derive(Debug, Clone, Copy)]
enum Pass {
    /// `(x: B×Hp×Wp×C, taps: kh·kw×C) → y: B×H×W×C`.
    Forward,
    /// `(dy: B×H×W×C, taps) → dx: B×Hp×Wp×C`.
    InputGrad { hp: usize, wp: usize },
    /// `(dy, x) → dtaps: kh·kw×C`.
    WeightGrad,
}

struct Depthwise {
    window: Window,
    pass: Pass,
}

/// The depthwise convolution of the padded, channels-last `x` (B×Hp×Wp×C) with `taps`
/// (kh·kw × C: tap `dy·kw + dx` of every channel) at `stride`: B×H×W×C with
/// H = (Hp − kh) / stride + 1 (likewise W), differentiable in both.
pub fn depthwise_conv(
    x: &Tensor,
    taps: &Tensor,
    kernel: [usize; 2],
    stride: usize,
) -> Result<Tensor> {
    let (_, hp, wp, c) = x.dims4()?;
    let [kh, kw] = kernel;
    if taps.dims() != [kh * kw, c] || kh > hp || kw > wp || stride == 0 {
        candle_core::bail!(
            "depthwise convolution: taps {:?} for a {kh}×{kw} kernel do not fit input {:?} at \
             stride {stride}",
            taps.dims(),
            x.dims()
        );
    }
    let op = Depthwise {
        window: Window { kh, kw, stride },
        pass: Pass::Forward,
    };
    x.contiguous()?.apply_op2(&taps.contiguous()?, op)
}

impl CustomOp2 for Depthwise {
    fn name(&self) -> &'static str {
        match self.pass {
            Pass::Forward => "depthwise-conv",
            Pass::InputGrad { .. } => "depthwise-conv-input-grad",
            Pass::WeightGrad => "depthwise-conv-weight-grad",
        }
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match (s1.dtype(), s2.dtype()) {
            (DType::F32, DType::F32) => self.run::<f32>(s1, l1, s2, l2),
            (DType::F64, DType::F64) => self.run::<f64>(s1, l1, s2, l2),
            (a, b) => candle_core::bail!("depthwise convolution: unsupported dtypes {a:?}, {b:?}"),
        }
    }

    fn bwd(
        &self,
        x: &Tensor,
        taps: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (_, hp, wp, _) = x.dims4()?;
        let grad = grad.contiguous()?;
        let op = |pass| Depthwise {
            window: self.window,
            pass,
        };
        let dx = grad.apply_op2_no_bwd(taps, &op(Pass::InputGrad { hp, wp }))?;
        let dtaps = grad.apply_op2_no_bwd(x, &op(Pass::WeightGrad))?;
        Ok((Some(dx), Some(dtaps)))
    }
}

/// A contiguous operand's values.
fn values<'a, T: WithDType>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    let (start, end) = l
        .contiguous_offsets()
        .ok_or_else(|| Error::msg("depthwise convolution: operands must be contiguous"))?;
    Ok(&s.as_slice::<T>()?[start..end])
}

fn dims4(l: &Layout) -> Result<[usize; 4]> {
    match l.dims() {
        &[a, b, c, d] => Ok([a, b, c, d]),
        d => candle_core::bail!("depthwise convolution: {d:?} is not 4-D"),
    }
}

/// `acc[i] += a[i] · b[i]` over channels.
fn fma<T: Copy + Mul<Output = T> + AddAssign>(acc: &mut [T], a: &[T], b: &[T]) {
    for ((o, &x), &y) in acc.iter_mut().zip(a).zip(b) {
        *o += x * y;
    }
}

impl Depthwise {
    fn run<T>(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)>
    where
        T: WithDType + Default + Mul<Output = T> + AddAssign,
    {
        let (a, b) = (values::<T>(s1, l1)?, values::<T>(s2, l2)?);
        let win = self.window;
        let [n, d1, d2, c] = dims4(l1)?;
        let taps = win.kh * win.kw;
        let (out, shape): (Vec<T>, Shape) = match self.pass {
            Pass::Forward => {
                // a: x (n, hp, wp, c); b: taps.
                let (hp, wp) = (d1, d2);
                let (h, w) = (win.out(hp, win.kh), win.out(wp, win.kw));
                let mut y = vec![T::default(); n * h * w * c];
                // One output row (w × c) per task.
                y.par_chunks_mut(w * c).enumerate().for_each(|(r, row)| {
                    let (i, oy) = (r / h, r % h);
                    for (ox, out) in row.chunks_mut(c).enumerate() {
                        for dy in 0..win.kh {
                            for dx in 0..win.kw {
                                let at = ((i * hp + win.at(oy, dy)) * wp + win.at(ox, dx)) * c;
                                fma(out, &b[(dy * win.kw + dx) * c..][..c], &a[at..][..c]);
                            }
                        }
                    }
                });
                (y, (n, h, w, c).into())
            }
            Pass::InputGrad { hp, wp } => {
                // a: dy (n, h, w, c); b: taps. Each image's gradient is its own task.
                let (h, w) = (d1, d2);
                let mut dx = vec![T::default(); n * hp * wp * c];
                dx.par_chunks_mut(hp * wp * c)
                    .enumerate()
                    .for_each(|(i, plane)| {
                        for oy in 0..h {
                            for ox in 0..w {
                                let g = &a[((i * h + oy) * w + ox) * c..][..c];
                                for dy in 0..win.kh {
                                    for dx in 0..win.kw {
                                        let at = (win.at(oy, dy) * wp + win.at(ox, dx)) * c;
                                        let tap = &b[(dy * win.kw + dx) * c..][..c];
                                        fma(&mut plane[at..at + c], tap, g);
                                    }
                                }
                            }
                        }
                    });
                (dx, (n, hp, wp, c).into())
            }
            Pass::WeightGrad => {
                // a: dy (n, h, w, c); b: x (n, hp, wp, c). Per-image sums, then their total.
                let (h, w) = (d1, d2);
                let [_, hp, wp, _] = dims4(l2)?;
                let per_image = |i: usize| {
                    let mut acc = vec![T::default(); taps * c];
                    for oy in 0..h {
                        for ox in 0..w {
                            let g = &a[((i * h + oy) * w + ox) * c..][..c];
                            for dy in 0..win.kh {
                                for dx in 0..win.kw {
                                    let at = ((i * hp + win.at(oy, dy)) * wp + win.at(ox, dx)) * c;
                                    let t = dy * win.kw + dx;
                                    fma(&mut acc[t * c..][..c], g, &b[at..][..c]);
                                }
                            }
                        }
                    }
                    acc
                };
                let dw = (0..n).into_par_iter().map(per_image).reduce(
                    || vec![T::default(); taps * c],
                    |mut s, x| {
                        for (s, x) in s.iter_mut().zip(x) {
                            *s += x;
                        }
                        s
                    },
                );
                (dw, (taps, c).into())
            }
        };
        Ok((T::to_cpu_storage_owned(out), shape))
    }
}
