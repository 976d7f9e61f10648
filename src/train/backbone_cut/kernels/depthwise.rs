//! Depthwise convolution as a candle operation. candle 0.11 has no depthwise kernel: its
//! grouped convolution runs one convolution per channel, and a sum of 25 shifted copies
//! spends its time allocating and broadcasting. This is the primitive candle lacks, like
//! its own convolutions: a forward kernel, and a backward pass made of two more kernels of
//! the same loops (the input's gradient scatters each output's gradient back through the
//! taps; the weight's correlates it with the input). The engine's tests check both against
//! central finite differences. It works channels-last (B×H×W×C), the layout the engine's
//! tails run in, so its inner loops run over contiguous channels.

use candle_core::{
    backend::BackendStorage, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor, WithDType,
};
use rayon::prelude::*;

use std::ops::{AddAssign, Mul};

use super::contiguous;

/// The operation's name in errors.
const OP: &str = "depthwise convolution";

/// Kernel height and width, stride, and zero padding (top, left, bottom, right).
#[derive(Debug, Clone, Copy)]
struct Window {
    kh: usize,
    kw: usize,
    stride: usize,
    pads: [usize; 4],
}

impl Window {
    /// Output rows and columns of an `h × w` input (only the windows that fit).
    fn out(&self, h: usize, w: usize) -> (usize, usize) {
        let [t, l, b, r] = self.pads;
        (
            (h + t + b - self.kh) / self.stride + 1,
            (w + l + r - self.kw) / self.stride + 1,
        )
    }

    /// The input row (or column) of `n` that output `out`'s tap `d` reads, padded by `lo`
    /// before; `None` in the padding.
    fn src(&self, out: usize, d: usize, lo: usize, n: usize) -> Option<usize> {
        (out * self.stride + d).checked_sub(lo).filter(|&i| i < n)
    }

    /// `f(ox, src, tap)` for each output `ox` of output row `oy` (`w` wide) and each tap
    /// whose input pixel `src` (row-major in the `hi × wi` input) is inside the image.
    fn row_taps(
        &self,
        oy: usize,
        w: usize,
        (hi, wi): (usize, usize),
        mut f: impl FnMut(usize, usize, usize),
    ) {
        let [top, left, ..] = self.pads;
        for dy in 0..self.kh {
            let Some(iy) = self.src(oy, dy, top, hi) else {
                continue;
            };
            for ox in 0..w {
                for dx in 0..self.kw {
                    if let Some(ix) = self.src(ox, dx, left, wi) {
                        f(ox, iy * wi + ix, dy * self.kw + dx);
                    }
                }
            }
        }
    }
}

/// Which of the three loops.
#[derive(Debug, Clone, Copy)]
enum Pass {
    /// `(x: B×Hi×Wi×C, taps: kh·kw×C) → y: B×H×W×C`.
    Forward,
    /// `(dy: B×H×W×C, taps) → dx: B×Hi×Wi×C`.
    InputGrad { hi: usize, wi: usize },
    /// `(dy, x) → dtaps: kh·kw×C`.
    WeightGrad,
}

struct Depthwise {
    window: Window,
    pass: Pass,
}

/// The depthwise convolution of the channels-last `x` (B×Hi×Wi×C), zero-padded by `pads`
/// (top, left, bottom, right: the kernel reads zeros there, no padded copy is made), with
/// `taps` (kh·kw × C: tap `dy·kw + dx` of every channel) at `stride`: B×H×W×C with
/// H = (Hi + top + bottom − kh) / stride + 1 (likewise W), differentiable in both.
pub fn depthwise_conv(
    x: &Tensor,
    taps: &Tensor,
    kernel: [usize; 2],
    stride: usize,
    pads: [usize; 4],
) -> Result<Tensor> {
    let (_, h, w, c) = x.dims4()?;
    let [kh, kw] = kernel;
    let [t, l, b, r] = pads;
    if taps.dims() != [kh * kw, c] || kh > h + t + b || kw > w + l + r || stride == 0 {
        candle_core::bail!(
            "depthwise convolution: taps {:?} for a {kh}×{kw} kernel do not fit input {:?} \
             padded by {pads:?} at stride {stride}",
            taps.dims(),
            x.dims()
        );
    }
    let op = Depthwise {
        window: Window {
            kh,
            kw,
            stride,
            pads,
        },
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
        let (_, hi, wi, _) = x.dims4()?;
        let grad = grad.contiguous()?;
        let op = |pass| Depthwise {
            window: self.window,
            pass,
        };
        let dx = grad.apply_op2_no_bwd(taps, &op(Pass::InputGrad { hi, wi }))?;
        let dtaps = grad.apply_op2_no_bwd(x, &op(Pass::WeightGrad))?;
        Ok((Some(dx), Some(dtaps)))
    }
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
        let (a, b) = (contiguous::<T>(s1, l1, OP)?, contiguous::<T>(s2, l2, OP)?);
        let win = self.window;
        let [n, d1, d2, c] = dims4(l1)?;
        let taps = win.kh * win.kw;
        let (out, shape): (Vec<T>, Shape) = match self.pass {
            Pass::Forward => {
                // a: x (n, hi, wi, c); b: taps.
                let (hi, wi) = (d1, d2);
                let (h, w) = win.out(hi, wi);
                let mut y = vec![T::default(); n * h * w * c];
                // One output row (w × c) per task.
                y.par_chunks_mut(w * c).enumerate().for_each(|(r, row)| {
                    let (i, oy) = (r / h, r % h);
                    win.row_taps(oy, w, (hi, wi), |ox, src, t| {
                        let at = (i * hi * wi + src) * c;
                        fma(&mut row[ox * c..][..c], &b[t * c..][..c], &a[at..][..c]);
                    });
                });
                (y, (n, h, w, c).into())
            }
            Pass::InputGrad { hi, wi } => {
                // a: dy (n, h, w, c); b: taps. Each image's gradient is its own task.
                let (h, w) = (d1, d2);
                let mut dx = vec![T::default(); n * hi * wi * c];
                dx.par_chunks_mut(hi * wi * c)
                    .enumerate()
                    .for_each(|(i, plane)| {
                        for oy in 0..h {
                            win.row_taps(oy, w, (hi, wi), |ox, src, t| {
                                let g = &a[((i * h + oy) * w + ox) * c..][..c];
                                fma(&mut plane[src * c..][..c], &b[t * c..][..c], g);
                            });
                        }
                    });
                (dx, (n, hi, wi, c).into())
            }
            Pass::WeightGrad => {
                // a: dy (n, h, w, c); b: x (n, hi, wi, c). Per-image sums, then their total.
                let (h, w) = (d1, d2);
                let [_, hi, wi, _] = dims4(l2)?;
                let per_image = |i: usize| {
                    let mut acc = vec![T::default(); taps * c];
                    for oy in 0..h {
                        win.row_taps(oy, w, (hi, wi), |ox, src, t| {
                            let g = &a[((i * h + oy) * w + ox) * c..][..c];
                            let x = &b[(i * hi * wi + src) * c..][..c];
                            fma(&mut acc[t * c..][..c], g, x);
                        });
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
