//! The geometry and weights the builder takes: input shape, padding, convolutions and
//! batch norms.

use anyhow::{ensure, Result};

/// Shape of the `input` tensor; `None` dimensions are symbolic (`N`, `H`, `W`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputShape {
    /// Batch size, or symbolic `N`.
    pub batch: Option<usize>,
    /// Number of channels (3 for images).
    pub channels: usize,
    /// Height, or symbolic `H`.
    pub height: Option<usize>,
    /// Width, or symbolic `W`.
    pub width: Option<usize>,
}

impl InputShape {
    /// An `N×C×H×W` input.
    pub fn nchw(
        batch: Option<usize>,
        channels: usize,
        height: Option<usize>,
        width: Option<usize>,
    ) -> Self {
        InputShape {
            batch,
            channels,
            height,
            width,
        }
    }
}

/// How a convolution or pooling pads its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// Explicit `[top, left, bottom, right]` pads.
    Explicit([usize; 4]),
    /// TensorFlow "SAME": output = ceil(in / stride), the odd pixel of padding at the end
    /// (ONNX `auto_pad = SAME_UPPER`).
    SameUpper,
    /// No padding.
    Valid,
}

/// Geometry of a 2-D convolution (square kernels and strides, as in every built-in model).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    /// Kernel side.
    pub kernel: usize,
    /// Stride in both directions.
    pub stride: usize,
    /// Padding.
    pub padding: Padding,
    /// Number of groups (the channel count for a depthwise convolution).
    pub group: usize,
}

impl ConvSpec {
    /// Symmetric explicit padding `pad` on every side (PyTorch's `padding=pad`).
    pub fn new(kernel: usize, stride: usize, pad: usize) -> Self {
        ConvSpec {
            kernel,
            stride,
            padding: Padding::Explicit([pad; 4]),
            group: 1,
        }
    }

    /// TensorFlow "SAME" padding.
    pub fn same(kernel: usize, stride: usize) -> Self {
        ConvSpec {
            kernel,
            stride,
            padding: Padding::SameUpper,
            group: 1,
        }
    }

    /// The same geometry with `group` groups.
    pub fn groups(mut self, group: usize) -> Self {
        self.group = group;
        self
    }
}

/// Convolution weights in PyTorch/ONNX layout `[out, in / group, kh, kw]`, with an optional bias.
#[derive(Debug, Clone, PartialEq)]
pub struct Conv2d {
    /// Output channels.
    pub out_channels: usize,
    /// Input channels per group.
    pub in_per_group: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// `out * in_per_group * kh * kw` weights, row-major.
    pub weight: Vec<f32>,
    /// One bias per output channel, if any.
    pub bias: Option<Vec<f32>>,
}

impl Conv2d {
    /// Wraps weights, checking the length against the shape.
    pub fn new(shape: [usize; 4], weight: Vec<f32>, bias: Option<Vec<f32>>) -> Result<Self> {
        let [o, i, kh, kw] = shape;
        ensure!(
            weight.len() == o * i * kh * kw,
            "conv weight has {} values, shape {shape:?} needs {}",
            weight.len(),
            o * i * kh * kw
        );
        if let Some(b) = &bias {
            ensure!(
                b.len() == o,
                "conv bias has {} values, expected {o}",
                b.len()
            );
        }
        Ok(Conv2d {
            out_channels: o,
            in_per_group: i,
            kh,
            kw,
            weight,
            bias,
        })
    }

    /// All-zero weights, no bias; `in_channels` is the full input channel count.
    pub fn zeros(out: usize, in_channels: usize, kh: usize, kw: usize, group: usize) -> Self {
        let i = in_channels / group.max(1);
        Conv2d {
            out_channels: out,
            in_per_group: i,
            kh,
            kw,
            weight: vec![0.0; out * i * kh * kw],
            bias: None,
        }
    }

    /// He (Kaiming) normal initialisation, std = sqrt(2 / fan_in), zero bias; `in_channels` is
    /// the full input channel count.
    pub fn he(
        rng: &mut crate::rng::Rng,
        out: usize,
        in_channels: usize,
        k: usize,
        group: usize,
    ) -> Self {
        let mut c = Conv2d::zeros(out, in_channels, k, k, group);
        let std = (2.0 / (c.in_per_group * k * k) as f32).sqrt();
        c.weight.iter_mut().for_each(|w| *w = rng.normal() * std);
        c
    }

    /// Folds an eval-mode batch norm that follows this convolution into its weights and bias.
    pub fn fold_bn(&mut self, bn: &BatchNorm) -> Result<()> {
        let o = self.out_channels;
        let lens = [bn.gamma.len(), bn.beta.len(), bn.mean.len(), bn.var.len()];
        ensure!(
            o > 0 && !self.weight.is_empty() && lens.iter().all(|&n| n == o),
            "batch norm has {lens:?} values, the convolution before it {o} channels"
        );
        let per = self.weight.len() / o;
        let bias = self.bias.get_or_insert_with(|| vec![0.0; o]);
        let chunks = self.weight.chunks_mut(per).zip(bias.iter_mut());
        for (c, (w, b)) in chunks.enumerate() {
            let scale = bn.gamma[c] / (bn.var[c] + bn.eps).sqrt();
            w.iter_mut().for_each(|w| *w *= scale);
            *b = (*b - bn.mean[c]) * scale + bn.beta[c];
        }
        Ok(())
    }
}

/// Eval-mode batch normalisation parameters: `y = (x - mean) / sqrt(var + eps) * gamma + beta`.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchNorm {
    /// Scale (PyTorch `weight`).
    pub gamma: Vec<f32>,
    /// Shift (PyTorch `bias`).
    pub beta: Vec<f32>,
    /// Running mean.
    pub mean: Vec<f32>,
    /// Running variance.
    pub var: Vec<f32>,
    /// Variance epsilon.
    pub eps: f32,
}

impl BatchNorm {
    /// The identity transform over `c` channels (PyTorch's freshly initialised batch norm).
    pub fn identity(c: usize, eps: f32) -> Self {
        BatchNorm {
            gamma: vec![1.0; c],
            beta: vec![0.0; c],
            mean: vec![0.0; c],
            var: vec![1.0; c],
            eps,
        }
    }
}
