//! Transformer building blocks in opset 13: constants, reshapes, linear layers (`MatMul` +
//! `Add`), layer norm (composed: opset 13 has no `LayerNormalization`), GELU via `Erf`,
//! multi-head self-attention via `MatMul` / `Softmax`, a two-layer MLP, broadcasting a
//! learned token over the batch, SeqPool, and rank-5 clip inputs / rank-2 or rank-3 outputs.
//!
//! Linear weights are stored transposed (`[in, out]`, named `KEY.weight_t`), so that a
//! `MatMul` of any-rank activations `[..., in]` gives `[..., out]`; the parameter count is
//! that of the PyTorch layer.

use super::attrs::{dim, value_info};
use super::{attr_int, attr_ints, Builder, InputShape, INPUT_NAME};
use tract_onnx::pb::{tensor_proto::DataType, GraphProto, TensorProto};

/// A linear layer already in the graph: `y = x · w + b`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LinearRef {
    /// The `[in, out]` weight initializer.
    pub weight: String,
    /// The `[out]` bias initializer, if any.
    pub bias: Option<String>,
}

/// A layer norm over the last axis already in the graph.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LayerNormRef {
    /// `[dim]` scale.
    pub gamma: String,
    /// `[dim]` shift.
    pub beta: String,
    /// Scalar epsilon.
    pub eps: String,
}

/// Multi-head self-attention weights: separate query, key and value projections (the
/// 1/√d scale folded into the query's), and the output projection.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AttentionRef {
    /// Query projection, pre-scaled by 1/√(dim / heads).
    pub q: LinearRef,
    /// Key projection.
    pub k: LinearRef,
    /// Value projection.
    pub v: LinearRef,
    /// Output projection.
    pub proj: LinearRef,
    /// Number of heads.
    pub heads: usize,
    /// Model width (heads × head size).
    pub dim: usize,
}

impl Builder {
    /// A new graph whose input is a clip `N×F×3×H×W` (`frames`, height and width fixed).
    pub fn new_clip(name: &str, frames: usize, height: usize, width: usize) -> Self {
        let dims = vec![
            dim(None, "N"),
            dim(Some(frames), "F"),
            dim(Some(3), "C"),
            dim(Some(height), "H"),
            dim(Some(width), "W"),
        ];
        let graph = GraphProto {
            name: name.into(),
            input: vec![value_info(INPUT_NAME, dims)],
            ..Default::default()
        };
        Builder {
            graph,
            input: InputShape::nchw(None, 3, Some(height), Some(width)),
            counter: 0,
            relu6_bounds: false,
        }
    }

    /// A 1-D `int64` constant (shapes, axes, slice bounds), uniquely named after `label`.
    pub fn const_i64(&mut self, label: &str, values: &[i64]) -> String {
        self.counter += 1;
        let name = format!("{label}_c{}", self.counter);
        self.graph.initializer.push(TensorProto {
            name: name.clone(),
            dims: vec![values.len() as i64],
            data_type: DataType::Int64 as i32,
            raw_data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            ..Default::default()
        });
        name
    }

    /// A scalar float constant (rank 0: not counted as a parameter).
    pub fn scalar(&mut self, label: &str, value: f32) -> String {
        self.counter += 1;
        let name = format!("{label}_s{}", self.counter);
        self.initializer(&name, &[], vec![value])
    }

    /// `x` reshaped to `shape` (ONNX semantics: 0 copies a dimension, -1 is inferred).
    pub fn reshape(&mut self, x: &str, shape: &[i64]) -> String {
        let s = self.const_i64("shape", shape);
        self.node("Reshape", "reshape", &[x, &s], vec![])
    }

    /// `x` with its axes permuted.
    pub fn transpose(&mut self, x: &str, perm: &[i64]) -> String {
        self.node(
            "Transpose",
            "transpose",
            &[x],
            vec![attr_ints("perm", perm)],
        )
    }

    /// `x[start..end]` along `axis`.
    pub fn slice(&mut self, x: &str, axis: i64, start: i64, end: i64) -> String {
        let (s, e, a) = (
            self.const_i64("start", &[start]),
            self.const_i64("end", &[end]),
            self.const_i64("axis", &[axis]),
        );
        self.node("Slice", "slice", &[x, &s, &e, &a], vec![])
    }

    /// Concatenation along `axis`.
    pub fn concat(&mut self, xs: &[&str], axis: i64) -> String {
        self.node("Concat", "concat", xs, vec![attr_int("axis", axis)])
    }

    /// Mean over `axes`, keeping them as size 1.
    pub fn reduce_mean(&mut self, x: &str, axes: &[i64]) -> String {
        let attrs = vec![attr_ints("axes", axes), attr_int("keepdims", 1)];
        self.node("ReduceMean", "mean", &[x], attrs)
    }

    /// Element-wise binary op `op` (`Mul`, `Sub`, `Div`, …).
    pub fn binary(&mut self, op: &str, a: &str, b: &str) -> String {
        self.node(op, &op.to_ascii_lowercase(), &[a, b], vec![])
    }

    /// Batched matrix product.
    pub fn matmul(&mut self, a: &str, b: &str) -> String {
        self.node("MatMul", "matmul", &[a, b], vec![])
    }

    /// Adds a linear layer's weights: `weight` in PyTorch layout `[out, inp]` (stored
    /// transposed as `KEY.weight_t`), `bias` `[out]`.
    pub fn linear_weights(
        &mut self,
        key: &str,
        weight: &[f32],
        bias: Option<Vec<f32>>,
        [out, inp]: [usize; 2],
    ) -> LinearRef {
        let mut t = vec![0f32; out * inp];
        for o in 0..out {
            for i in 0..inp {
                t[i * out + o] = weight[o * inp + i];
            }
        }
        let weight = self.initializer(&format!("{key}.weight_t"), &[inp, out], t);
        let bias = bias.map(|b| self.initializer(&format!("{key}.bias"), &[out], b));
        LinearRef { weight, bias }
    }

    /// `x · w (+ b)` over the last axis of `x`.
    pub fn apply_linear(&mut self, x: &str, l: &LinearRef) -> String {
        let y = self.matmul(x, &l.weight);
        match &l.bias {
            Some(b) => self.add(&y, b),
            None => y,
        }
    }

    /// Adds a layer norm's weights.
    pub fn layer_norm_weights(
        &mut self,
        key: &str,
        gamma: Vec<f32>,
        beta: Vec<f32>,
        eps: f32,
    ) -> LayerNormRef {
        let d = gamma.len();
        LayerNormRef {
            gamma: self.initializer(&format!("{key}.weight"), &[d], gamma),
            beta: self.initializer(&format!("{key}.bias"), &[d], beta),
            eps: self.scalar(&format!("{key}.eps"), eps),
        }
    }

    /// Layer norm over the last axis: `(x - mean) / sqrt(var + eps) · γ + β`.
    pub fn apply_layer_norm(&mut self, x: &str, ln: &LayerNormRef) -> String {
        let mean = self.reduce_mean(x, &[-1]);
        let d = self.binary("Sub", x, &mean);
        let sq = self.binary("Mul", &d, &d);
        let var = self.reduce_mean(&sq, &[-1]);
        let var = self.add(&var, &ln.eps);
        let sd = self.node("Sqrt", "sqrt", &[&var], vec![]);
        let n = self.binary("Div", &d, &sd);
        let y = self.binary("Mul", &n, &ln.gamma);
        self.add(&y, &ln.beta)
    }

    /// Exact GELU: `x · (1 + erf(x / √2)) / 2`.
    pub fn gelu(&mut self, x: &str) -> String {
        let r = self.scalar("gelu.inv_sqrt2", std::f32::consts::FRAC_1_SQRT_2);
        let half = self.scalar("gelu.half", 0.5);
        let one = self.scalar("gelu.one", 1.0);
        let s = self.binary("Mul", x, &r);
        let e = self.node("Erf", "erf", &[&s], vec![]);
        let e = self.add(&e, &one);
        let y = self.binary("Mul", x, &e);
        self.binary("Mul", &y, &half)
    }

    /// `fc2(gelu(fc1(x)))`.
    pub fn mlp(&mut self, x: &str, fc1: &LinearRef, fc2: &LinearRef) -> String {
        let h = self.apply_linear(x, fc1);
        let h = self.gelu(&h);
        self.apply_linear(&h, fc2)
    }

    /// Multi-head self-attention over the tokens of `x` (`[B, T, dim]` → `[B, T, dim]`).
    pub fn attention(&mut self, x: &str, a: &AttentionRef) -> String {
        let (h, dh) = (a.heads as i64, (a.dim / a.heads) as i64);
        let split = |b: &mut Builder, l: &LinearRef, perm: &[i64]| {
            let y = b.apply_linear(x, l);
            let y = b.reshape(&y, &[0, 0, h, dh]);
            b.transpose(&y, perm)
        };
        let q = split(self, &a.q, &[0, 2, 1, 3]); // [B, h, T, dh]
        let k = split(self, &a.k, &[0, 2, 3, 1]); // [B, h, dh, T]
        let v = split(self, &a.v, &[0, 2, 1, 3]); // [B, h, T, dh]
        let scores = self.matmul(&q, &k);
        let w = self.node("Softmax", "softmax", &[&scores], vec![attr_int("axis", -1)]);
        let o = self.matmul(&w, &v);
        let o = self.transpose(&o, &[0, 2, 1, 3]);
        let o = self.reshape(&o, &[0, 0, a.dim as i64]);
        self.apply_linear(&o, &a.proj)
    }

    /// A learned `[1, 1, D]` token broadcast to `[B, 1, D]`, `B` the first dimension of `like`.
    pub fn batch_token(&mut self, token: &str, like: &str, d: usize) -> String {
        let shape = self.node("Shape", "shape", &[like], vec![]);
        let b = self.slice(&shape, 0, 0, 1);
        let rest = self.const_i64("token_shape", &[1, d as i64]);
        let target = self.concat(&[&b, &rest], 0);
        self.node("Expand", "expand", &[token, &target], vec![])
    }

    /// SeqPool (CCT): `softmax_T(x · w + b)ᵀ · x`, `[B, T, D]` → `[B, D]`.
    pub fn seq_pool(&mut self, x: &str, pool: &LinearRef, d: usize) -> String {
        let logits = self.apply_linear(x, pool); // [B, T, 1]
        let w = self.node("Softmax", "softmax", &[&logits], vec![attr_int("axis", 1)]);
        let wt = self.transpose(&w, &[0, 2, 1]); // [B, 1, T]
        let y = self.matmul(&wt, x); // [B, 1, D]
        self.reshape(&y, &[0, d as i64])
    }

    /// Declares `x` as a rank-3 output `N×T×D`.
    pub fn output_3d(&mut self, x: &str, tokens: Option<usize>, d: Option<usize>) {
        let dims = vec![dim(None, "N"), dim(tokens, "T"), dim(d, "D")];
        self.finish_output(x, dims);
    }
}
