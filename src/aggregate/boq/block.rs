//! One BoQ block (`BoQBlock` of `src/boq.py`): a post-norm Transformer encoder layer over the
//! map's tokens (`nn.TransformerEncoderLayer`, ReLU, feed-forward 4·D, no dropout), learned
//! queries refined by self-attention (`q + attn(q, q, q)`, LayerNorm), and a cross-attention
//! from the queries to the encoded tokens, LayerNorm'd. It returns the encoded tokens (the
//! next block's input) and the Q×D output.

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::super::attention::MultiheadAttention;
use super::super::rrm::LayerNorm;
use super::super::Linear;
use crate::rng::Rng;
use crate::trainable::Param;

/// `nn.TransformerEncoderLayer(d, heads, 4d, dropout=0, batch_first)`: post-norm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EncoderLayer {
    /// `self_attn`.
    pub self_attn: MultiheadAttention,
    /// `linear1`: D → 4D.
    pub linear1: Linear,
    /// `linear2`: 4D → D.
    pub linear2: Linear,
    /// `norm1`, after the attention's residual sum.
    pub norm1: LayerNorm,
    /// `norm2`, after the feed-forward's.
    pub norm2: LayerNorm,
}

/// A BoQ block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoqBlock {
    /// `encoder`.
    pub encoder: EncoderLayer,
    /// `queries`: Q×D.
    #[serde(with = "super::super::packed")]
    pub queries: Vec<f32>,
    /// `self_attn` of the queries.
    pub self_attn: MultiheadAttention,
    /// `norm_q`.
    pub norm_q: LayerNorm,
    /// `cross_attn`, queries over the tokens.
    pub cross_attn: MultiheadAttention,
    /// `norm_out`.
    pub norm_out: LayerNorm,
}

/// Each row of `x` (`d` wide) LayerNorm'd in place.
fn norm_rows(ln: &LayerNorm, x: &mut [f32], d: usize) {
    x.chunks_exact_mut(d).for_each(|row| ln.apply(row));
}

/// `x += y`, element by element.
fn add(x: &mut [f32], y: &[f32]) {
    x.iter_mut().zip(y).for_each(|(a, b)| *a += b);
}

impl EncoderLayer {
    fn new(d: usize, heads: usize, seed: u64) -> Result<EncoderLayer> {
        Ok(EncoderLayer {
            self_attn: MultiheadAttention::new(d, heads, seed)?,
            linear1: Linear::init(d, 4 * d, seed.wrapping_add(3))?,
            linear2: Linear::init(4 * d, d, seed.wrapping_add(4))?,
            norm1: LayerNorm::identity(d),
            norm2: LayerNorm::identity(d),
        })
    }

    /// `x` (N×D tokens) through the layer.
    fn forward(&self, x: &[f32], n: usize) -> Vec<f32> {
        let d = self.norm1.weight.len();
        let mut x = x.to_vec();
        let a = self.self_attn.forward(&x, n, &x, n);
        add(&mut x, &a);
        norm_rows(&self.norm1, &mut x, d);
        let mut hidden = self.linear1.apply_rows(&x, n);
        hidden.iter_mut().for_each(|v| *v = v.max(0.0));
        add(&mut x, &self.linear2.apply_rows(&hidden, n));
        norm_rows(&self.norm2, &mut x, d);
        x
    }
}

/// `prefix.name.weight` and `.bias` of a LayerNorm or Linear.
fn pair<'a>(prefix: &str, name: &str, w: &'a [f32], b: &'a [f32], ws: &[usize]) -> [Param<'a>; 2] {
    [
        Param::new(format!("{prefix}.{name}.weight"), ws, w),
        Param::new(format!("{prefix}.{name}.bias"), &[b.len()], b),
    ]
}

impl BoqBlock {
    /// PyTorch's initialisation (queries standard normal) for width `d`.
    pub fn new(d: usize, queries: usize, heads: usize, seed: u64) -> Result<BoqBlock> {
        let mut rng = Rng::new(seed.wrapping_add(10));
        Ok(BoqBlock {
            encoder: EncoderLayer::new(d, heads, seed)?,
            queries: (0..queries * d).map(|_| rng.normal()).collect(),
            self_attn: MultiheadAttention::new(d, heads, seed.wrapping_add(20))?,
            norm_q: LayerNorm::identity(d),
            cross_attn: MultiheadAttention::new(d, heads, seed.wrapping_add(30))?,
            norm_out: LayerNorm::identity(d),
        })
    }

    /// Width D.
    pub fn dim(&self) -> usize {
        self.norm_q.weight.len()
    }

    /// Learned queries Q.
    pub fn query_count(&self) -> usize {
        self.queries.len() / self.dim()
    }

    /// The encoded tokens (N×D) and the block's output (Q×D) for tokens `x` (N×D).
    pub fn forward(&self, x: &[f32], n: usize) -> (Vec<f32>, Vec<f32>) {
        let (d, nq) = (self.dim(), self.query_count());
        let x = self.encoder.forward(x, n);
        let mut q = self.queries.clone();
        let a = self.self_attn.forward(&q, nq, &q, nq);
        add(&mut q, &a);
        norm_rows(&self.norm_q, &mut q, d);
        let mut out = self.cross_attn.forward(&q, nq, &x, n);
        norm_rows(&self.norm_out, &mut out, d);
        (x, out)
    }

    /// Its parameters under `prefix` (`boqs.{i}`), in the state dict's order.
    pub fn params(&self, prefix: &str) -> Vec<Param<'_>> {
        let (d, e) = (self.dim(), &self.encoder);
        let ep = format!("{prefix}.encoder");
        let mut out = e.self_attn.params(&format!("{ep}.self_attn"));
        let (l1, l2) = (&e.linear1, &e.linear2);
        out.extend(pair(&ep, "linear1", &l1.weight, &l1.bias, &[4 * d, d]));
        out.extend(pair(&ep, "linear2", &l2.weight, &l2.bias, &[d, 4 * d]));
        for (name, ln) in [("norm1", &e.norm1), ("norm2", &e.norm2)] {
            out.extend(pair(&ep, name, &ln.weight, &ln.bias, &[d]));
        }
        out.push(Param::new(
            format!("{prefix}.queries"),
            &[1, self.query_count(), d],
            &self.queries,
        ));
        out.extend(self.self_attn.params(&format!("{prefix}.self_attn")));
        out.extend(pair(
            prefix,
            "norm_q",
            &self.norm_q.weight,
            &self.norm_q.bias,
            &[d],
        ));
        out.extend(self.cross_attn.params(&format!("{prefix}.cross_attn")));
        let no = &self.norm_out;
        out.extend(pair(prefix, "norm_out", &no.weight, &no.bias, &[d]));
        out
    }

    /// The same, mutably.
    pub fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let e = &mut self.encoder;
        let mut out = e.self_attn.params_mut();
        out.extend([
            &mut e.linear1.weight[..],
            &mut e.linear1.bias,
            &mut e.linear2.weight,
            &mut e.linear2.bias,
            &mut e.norm1.weight,
            &mut e.norm1.bias,
            &mut e.norm2.weight,
            &mut e.norm2.bias,
            &mut self.queries,
        ]);
        out.extend(self.self_attn.params_mut());
        out.extend([&mut self.norm_q.weight[..], &mut self.norm_q.bias]);
        out.extend(self.cross_attn.params_mut());
        out.extend([&mut self.norm_out.weight[..], &mut self.norm_out.bias]);
        out
    }

    /// Its graph: encoded tokens and output for `x` (B×N×D).
    #[cfg(feature = "train")]
    pub fn graph(
        &self,
        vars: &crate::trainable::graph::Vars,
        prefix: &str,
        x: &candle_core::Tensor,
    ) -> Result<(candle_core::Tensor, candle_core::Tensor)> {
        let ep = format!("{prefix}.encoder");
        let e = &self.encoder;
        let a = e.self_attn.graph(vars, &format!("{ep}.self_attn"), x, x)?;
        let x = vars.layer_norm(&(x + a)?, &format!("{ep}.norm1"))?;
        let hidden = vars.linear(&x, &format!("{ep}.linear1"))?.relu()?;
        let f = vars.linear(&hidden, &format!("{ep}.linear2"))?;
        let x = vars.layer_norm(&(x + f)?, &format!("{ep}.norm2"))?;
        let b = x.dim(0)?;
        let q = vars.get(&format!("{prefix}.queries"))?;
        let q = q.broadcast_as((b, q.dim(1)?, q.dim(2)?))?.contiguous()?;
        let a = self
            .self_attn
            .graph(vars, &format!("{prefix}.self_attn"), &q, &q)?;
        let q = vars.layer_norm(&(q + a)?, &format!("{prefix}.norm_q"))?;
        let out = (self.cross_attn).graph(vars, &format!("{prefix}.cross_attn"), &q, &x)?;
        let out = vars.layer_norm(&out, &format!("{prefix}.norm_out"))?;
        Ok((x, out))
    }
}
