//! A backbone tail ([`Tail`]) as a candle graph over its parameters by their initializer
//! names: the training side of the tail whose service forward is the ONNX model itself.

use anyhow::{ensure, Result};
use candle_core::Tensor;

use super::kernels::bias::bias_add;
use super::kernels::clamp::clamp;
use super::kernels::depthwise::depthwise_conv;
use super::{Op, Pads, Tail};
use crate::trainable::graph::Vars;

/// `(top, left, bottom, right)` padding of a `kernel` window at `stride` over `h`×`w`.
fn padding(pads: Pads, kernel: [usize; 2], stride: usize, h: usize, w: usize) -> [usize; 4] {
    match pads {
        Pads::Explicit(p) => p,
        Pads::Same { upper } => {
            // ONNX: ceil(n / stride) outputs, the padding they need split in two.
            let total =
                |n: usize, k: usize| ((n.div_ceil(stride) - 1) * stride + k).saturating_sub(n);
            let (th, tw) = (total(h, kernel[0]), total(w, kernel[1]));
            let split = |t: usize| {
                if upper {
                    (t / 2, t - t / 2)
                } else {
                    (t - t / 2, t / 2)
                }
            };
            let ((t, b), (l, r)) = (split(th), split(tw));
            [t, l, b, r]
        }
    }
}

/// Zero padding of a channels-last `x` (B×H×W×C).
fn pad(x: &Tensor, [t, l, b, r]: [usize; 4]) -> Result<Tensor> {
    let mut y = x.clone();
    if t + b > 0 {
        y = y.pad_with_zeros(1, t, b)?;
    }
    if l + r > 0 {
        y = y.pad_with_zeros(2, l, r)?;
    }
    Ok(y)
}

/// `f` on the channels-first (B×C×H×W) view of a channels-last `x`, its result back in
/// channels-last.
fn channels_first(x: &Tensor, f: impl FnOnce(&Tensor) -> Result<Tensor>) -> Result<Tensor> {
    Ok(f(&x.permute((0, 3, 1, 2))?.contiguous()?)?
        .permute((0, 2, 3, 1))?
        .contiguous()?)
}

/// A convolution of the channels-last `a` (see [`Op::Conv`]). Depthwise ones run on the
/// engine's kernel and 1×1 ones as one matrix product (candle's convolution backward is far
/// slower than both); the rest on candle's convolution.
fn conv<'v>(a: &Tensor, param: impl Fn(usize) -> Result<&'v Tensor>, op: &Op) -> Result<Tensor> {
    let Op::Conv {
        weight,
        bias,
        kernel,
        stride,
        pads,
        group,
    } = op
    else {
        unreachable!("conv is called on Conv nodes")
    };
    let (_, h, w, c) = a.dims4()?;
    let pads = padding(*pads, *kernel, *stride, h, w);
    let wt = param(*weight)?;
    let (out, ..) = wt.dims4()?;
    let y = if *group == c && *group > 1 && out == c {
        // The kernel reads the padding as zeros itself: no padded copy.
        let taps = wt.reshape((c, kernel[0] * kernel[1]))?.t()?;
        depthwise_conv(a, &taps, *kernel, *stride, pads)?
    } else {
        let padded = pad(a, pads)?;
        // Only the rows and columns a window reaches: candle's convolution backward sizes
        // the input gradient's width from the height's remainder (0.11).
        let (_, hp, wp, _) = padded.dims4()?;
        let used = |n: usize, k: usize| (n - k) / stride * stride + k;
        let padded = padded
            .narrow(1, 0, used(hp, kernel[0]))?
            .narrow(2, 0, used(wp, kernel[1]))?;
        if *kernel == [1, 1] && *stride == 1 && *group == 1 {
            let (b, h, w, _) = padded.dims4()?;
            padded
                .reshape((b * h * w, c))?
                .matmul(&wt.reshape((out, c))?.t()?)?
                .reshape((b, h, w, out))?
        } else {
            channels_first(&padded, |x| Ok(x.conv2d(wt, 0, *stride, 1, *group)?))?
        }
    };
    Ok(match bias {
        Some(b) => bias_add(&y, param(*b)?)?,
        None => y,
    })
}

/// A `k`×`k` max pool at stride `k` of the channels-last `x` (B×H×W×C; the rows and columns
/// past the last whole window dropped, as ONNX's floor mode does), as a maximum over each
/// window's cells. Not candle's `max_pool2d`: its backward (0.11) multiplies the gradient by
/// the share of maxima in the window instead of dividing by their count, k² too small for
/// a window with one maximum.
fn max_pool(x: &Tensor, k: usize) -> Result<Tensor> {
    let (b, h, w, c) = x.dims4()?;
    let (oh, ow) = (h / k, w / k);
    Ok(x.narrow(1, 0, oh * k)?
        .narrow(2, 0, ow * k)?
        .contiguous()?
        .reshape((b, oh, k, ow, k, c))?
        .max(4)?
        .max(2)?)
}

/// The tail's output (B×C×H×W) for the cut tensor `x` (B×C×H×W), its parameters read from
/// `vars` by their initializer names. It runs channels-last inside, where the depthwise and
/// 1×1 convolutions are contiguous over channels.
pub fn forward(tail: &Tail, vars: &Vars, x: &Tensor) -> Result<Tensor> {
    let param = |i: usize| vars.get(&tail.params[i].name);
    let mut values: Vec<Tensor> = vec![x.permute((0, 2, 3, 1))?.contiguous()?];
    for n in &tail.nodes {
        let a = &values[n.inputs[0]];
        let y = match &n.op {
            op @ Op::Conv { .. } => conv(a, param, op)?,
            Op::Relu => clamp(a, 0.0, f32::INFINITY)?,
            Op::Clip { lo, hi } => clamp(a, *lo, *hi)?,
            Op::Add => (a + &values[n.inputs[1]])?,
            Op::BatchNorm {
                scale,
                bias,
                mean,
                var,
                eps,
            } => {
                let inv: Vec<f32> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
                let constant = |v: &[f32]| -> Result<Tensor> {
                    Ok(Tensor::from_slice(v, v.len(), a.device())?.to_dtype(a.dtype())?)
                };
                let scaled = a
                    .broadcast_sub(&constant(mean)?)?
                    .broadcast_mul(&constant(&inv)?)?
                    .broadcast_mul(param(*scale)?)?;
                bias_add(&scaled, param(*bias)?)?
            }
            Op::MaxPool {
                kernel,
                stride,
                pads,
            } => {
                ensure!(
                    *pads == Pads::Explicit([0; 4]) && kernel == stride,
                    "tail node {}: only unpadded max pools whose stride is their kernel can be \
                     trained",
                    n.name
                );
                max_pool(a, *kernel)?
            }
        };
        values.push(y);
    }
    let last = values.pop().expect("a tail has nodes");
    Ok(last.permute((0, 3, 1, 2))?.contiguous()?)
}
