//! A backbone tail ([`crate::train::tail::Tail`]) as a candle graph.

use anyhow::{ensure, Result};
use candle_core::Tensor;

use crate::train::tail::{Op, Pads, Tail};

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

fn pad(x: &Tensor, [t, l, b, r]: [usize; 4]) -> Result<Tensor> {
    let mut y = x.clone();
    if t + b > 0 {
        y = y.pad_with_zeros(2, t, b)?;
    }
    if l + r > 0 {
        y = y.pad_with_zeros(3, l, r)?;
    }
    Ok(y)
}

/// A depthwise, stride-1 convolution as a sum of shifted, per-channel scaled copies. candle
/// 0.11 has no depthwise kernel: its grouped convolution runs one convolution per channel
/// (a forward + backward step of EfficientNet-Lite0's last stage on 12 maps: 12.9 s that way,
/// 5.2 s this way, each shifted copy made contiguous before the product).
fn depthwise(x: &Tensor, weight: &Tensor, kernel: [usize; 2]) -> Result<Tensor> {
    let (b, c, hp, wp) = x.dims4()?;
    let (h, w) = (hp + 1 - kernel[0], wp + 1 - kernel[1]);
    let mut sum: Option<Tensor> = None;
    for dy in 0..kernel[0] {
        for dx in 0..kernel[1] {
            let tap = weight
                .narrow(2, dy, 1)?
                .narrow(3, dx, 1)?
                .reshape((1, c, 1, 1))?;
            let term = x
                .narrow(2, dy, h)?
                .narrow(3, dx, w)?
                .contiguous()?
                .broadcast_mul(&tap)?;
            sum = Some(match sum {
                Some(s) => (s + term)?,
                None => term,
            });
        }
    }
    let out = sum.expect("a kernel has taps");
    debug_assert_eq!(out.dims4()?, (b, c, h, w));
    Ok(out)
}

/// The tail's output for the cut tensor `x` (B×C×H×W), its parameters `params` (variables
/// to train, or constants), laid out as [`Tail::params`].
pub fn forward(tail: &Tail, params: &[Tensor], x: &Tensor) -> Result<Tensor> {
    ensure!(
        params.len() == tail.params.len(),
        "tail parameters do not match the tail"
    );
    let mut values: Vec<Tensor> = vec![x.clone()];
    for n in &tail.nodes {
        let a = &values[n.inputs[0]];
        let y = match &n.op {
            Op::Conv {
                weight,
                bias,
                kernel,
                stride,
                pads,
                group,
            } => {
                let (_, c, h, w) = a.dims4()?;
                let padded = pad(a, padding(*pads, *kernel, *stride, h, w))?;
                // Only the rows and columns a window reaches: candle's convolution backward
                // sizes the input gradient's width from the height's remainder (0.11).
                let (_, _, hp, wp) = padded.dims4()?;
                let used = |n: usize, k: usize| (n - k) / stride * stride + k;
                let padded =
                    padded
                        .narrow(2, 0, used(hp, kernel[0]))?
                        .narrow(3, 0, used(wp, kernel[1]))?;
                let wt = &params[*weight];
                let y = if *group == c && *group > 1 && *stride == 1 && wt.dims4()?.0 == c {
                    depthwise(&padded, wt, *kernel)?
                } else {
                    padded.conv2d(wt, 0, *stride, 1, *group)?
                };
                match bias {
                    Some(b) => y.broadcast_add(&params[*b].reshape((1, (), 1, 1))?)?,
                    None => y,
                }
            }
            Op::Relu => a.relu()?,
            Op::Clip { lo, hi } => a.clamp(*lo, *hi)?,
            Op::Add => (a + &values[n.inputs[1]])?,
            Op::BatchNorm {
                scale,
                bias,
                mean,
                var,
                eps,
            } => {
                let c = mean.len();
                let inv: Vec<f32> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
                let shape = (1, c, 1, 1);
                let mean = Tensor::from_slice(mean, shape, a.device())?.to_dtype(a.dtype())?;
                let inv = Tensor::from_slice(&inv, shape, a.device())?.to_dtype(a.dtype())?;
                a.broadcast_sub(&mean)?
                    .broadcast_mul(&inv)?
                    .broadcast_mul(&params[*scale].reshape(shape)?)?
                    .broadcast_add(&params[*bias].reshape(shape)?)?
            }
            Op::MaxPool {
                kernel,
                stride,
                pads,
            } => {
                ensure!(
                    *pads == Pads::Explicit([0; 4]),
                    "tail node {}: padded max pools cannot be trained",
                    n.name
                );
                a.max_pool2d_with_stride(*kernel, *stride)?
            }
        };
        values.push(y);
    }
    Ok(values.pop().expect("a tail has nodes"))
}
