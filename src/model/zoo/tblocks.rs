//! What the transformer backbones ([`super::vit`], [`super::timesformer`], [`super::cct`])
//! share: their build options, the geometry of an encoder, and loading its layers from a
//! state dict (PyTorch names) or drawing them at random (seeded; linear weights N(0, 0.02²)
//! as timm initialises them, zero biases, identity layer norms).

use super::Params;
use crate::model::onnx_build::{AttentionRef, Builder, LayerNormRef, LinearRef};
use anyhow::{ensure, Result};

/// Standard deviation of random linear weights, tokens and position embeddings.
pub const INIT_STD: f32 = 0.02;

/// The transformer flags of `vgloc models build`; `None`: the architecture's published value.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct TransformerOptions {
    /// Number of encoder blocks (a checkpoint's first N blocks are used).
    pub blocks: Option<usize>,
    /// Frames per clip (TimeSformer only; default 3).
    pub frames: Option<usize>,
    /// Model width (small test models; must divide by `heads`).
    pub width: Option<usize>,
    /// Attention heads (small test models).
    pub heads: Option<usize>,
    /// CCT: end with SeqPool (one `N×D` descriptor per image) instead of the tokens.
    pub seqpool: bool,
}

/// Geometry of a transformer encoder.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Encoder {
    /// Token width D.
    pub dim: usize,
    /// Attention heads.
    pub heads: usize,
    /// Hidden width of the MLP.
    pub hidden: usize,
    /// Number of blocks.
    pub blocks: usize,
    /// Layer norm epsilon.
    pub eps: f32,
    /// Whether the query/key/value projection has a bias.
    pub qkv_bias: bool,
}

impl Encoder {
    /// The published geometry with the overrides of `opts` (width scales the MLP by the
    /// same ratio); checks that the numbers fit together.
    pub fn with(mut self, opts: &TransformerOptions, max_blocks: usize) -> Result<Self> {
        let ratio = self.hidden / self.dim;
        if let Some(w) = opts.width {
            self.dim = w;
            self.hidden = w * ratio;
        }
        self.heads = opts.heads.unwrap_or(self.heads);
        self.blocks = opts.blocks.unwrap_or(self.blocks);
        ensure!(
            (1..=max_blocks).contains(&self.blocks),
            "--blocks must be between 1 and {max_blocks} (got {})",
            self.blocks
        );
        ensure!(
            self.heads > 0 && self.dim > 0 && self.dim.is_multiple_of(self.heads),
            "the width {} must be a positive multiple of the {} heads",
            self.dim,
            self.heads
        );
        Ok(self)
    }

    /// Parameters of one plain (pre-norm ViT / CCT) block.
    pub fn block_params(&self) -> usize {
        let d = self.dim;
        let qkv = 3 * d * d + if self.qkv_bias { 3 * d } else { 0 };
        2 * 2 * d + qkv + d * d + d + d * self.hidden + self.hidden + self.hidden * d + d
    }
}

/// `shape` values of `key`, or random N(0, std²) ones.
pub fn array(p: &mut Params, key: &str, shape: &[usize], std: f32) -> Result<Vec<f32>> {
    if let Params::Random(rng) = p {
        let n: usize = shape.iter().product();
        return Ok((0..n).map(|_| rng.normal() * std).collect());
    }
    Ok(p.tensor(key, shape)?
        .map(|t| t.data.clone())
        .unwrap_or_default())
}

/// `shape` values of `key`, or `value` everywhere.
pub fn filled(p: &mut Params, key: &str, shape: &[usize], value: f32) -> Result<Vec<f32>> {
    if let Params::Random(_) = p {
        return Ok(vec![value; shape.iter().product()]);
    }
    Ok(p.tensor(key, shape)?
        .map(|t| t.data.clone())
        .unwrap_or_default())
}

/// Linear layer `key` (`key.weight` `[out, inp]`, `key.bias` `[out]` when `bias`).
pub fn linear(
    b: &mut Builder,
    p: &mut Params,
    key: &str,
    [out, inp]: [usize; 2],
    bias: bool,
) -> Result<LinearRef> {
    let w = array(p, &format!("{key}.weight"), &[out, inp], INIT_STD)?;
    let bv = match bias {
        true => Some(filled(p, &format!("{key}.bias"), &[out], 0.0)?),
        false => None,
    };
    Ok(b.linear_weights(key, &w, bv, [out, inp]))
}

/// Layer norm `key` over `d` channels.
pub fn layer_norm(
    b: &mut Builder,
    p: &mut Params,
    key: &str,
    d: usize,
    eps: f32,
) -> Result<LayerNormRef> {
    let g = filled(p, &format!("{key}.weight"), &[d], 1.0)?;
    let beta = filled(p, &format!("{key}.bias"), &[d], 0.0)?;
    Ok(b.layer_norm_weights(key, g, beta, eps))
}

/// Attention `qkv_key` (one `[3D, D]` projection, split here into query, key and value,
/// the query scaled by 1/√(D / heads)) with output projection `proj_key`.
pub fn attention(
    b: &mut Builder,
    p: &mut Params,
    (qkv_key, proj_key): (&str, &str),
    e: &Encoder,
) -> Result<AttentionRef> {
    let d = e.dim;
    let w = array(p, &format!("{qkv_key}.weight"), &[3 * d, d], INIT_STD)?;
    let bias = match e.qkv_bias {
        true => Some(filled(p, &format!("{qkv_key}.bias"), &[3 * d], 0.0)?),
        false => None,
    };
    let scale = ((d / e.heads) as f32).powf(-0.5);
    let mut part = |i: usize, name: &str, s: f32| {
        let rows: Vec<f32> = w[i * d * d..(i + 1) * d * d]
            .iter()
            .map(|v| v * s)
            .collect();
        let bv = bias
            .as_ref()
            .map(|bv| bv[i * d..(i + 1) * d].iter().map(|v| v * s).collect());
        b.linear_weights(&format!("{qkv_key}.{name}"), &rows, bv, [d, d])
    };
    let (q, k, v) = (part(0, "q", scale), part(1, "k", 1.0), part(2, "v", 1.0));
    let proj = linear(b, p, proj_key, [d, d], true)?;
    Ok(AttentionRef {
        q,
        k,
        v,
        proj,
        heads: e.heads,
        dim: d,
    })
}

/// The MLP of block `pre` (`pre.{fc1,fc2}`, or CCT's `pre.{linear1,linear2}`).
pub fn mlp(
    b: &mut Builder,
    p: &mut Params,
    (fc1, fc2): (&str, &str),
    e: &Encoder,
) -> Result<(LinearRef, LinearRef)> {
    Ok((
        linear(b, p, fc1, [e.hidden, e.dim], true)?,
        linear(b, p, fc2, [e.dim, e.hidden], true)?,
    ))
}

/// A pre-norm ViT block `pre` (timm names: `norm1`, `attn.qkv`, `attn.proj`, `norm2`,
/// `mlp.fc1`, `mlp.fc2`): `x + attn(norm1(x))`, then `x + mlp(norm2(x))`.
pub fn vit_block(
    b: &mut Builder,
    p: &mut Params,
    pre: &str,
    x: &str,
    e: &Encoder,
) -> Result<String> {
    let n1 = layer_norm(b, p, &format!("{pre}.norm1"), e.dim, e.eps)?;
    let keys = (format!("{pre}.attn.qkv"), format!("{pre}.attn.proj"));
    let a = attention(b, p, (&keys.0, &keys.1), e)?;
    let n2 = layer_norm(b, p, &format!("{pre}.norm2"), e.dim, e.eps)?;
    let keys = (format!("{pre}.mlp.fc1"), format!("{pre}.mlp.fc2"));
    let (fc1, fc2) = mlp(b, p, (&keys.0, &keys.1), e)?;
    let h = b.apply_layer_norm(x, &n1);
    let h = b.attention(&h, &a);
    let x = b.add(x, &h);
    let h = b.apply_layer_norm(&x, &n2);
    let h = b.mlp(&h, &fc1, &fc2);
    Ok(b.add(&x, &h))
}

/// Patch embedding `key` (a `patch`×`patch` convolution of stride `patch` with bias):
/// `[B, 3, H, W]` → `[B, P, D]` tokens, row-major patches.
pub fn patch_embed(
    b: &mut Builder,
    p: &mut Params,
    key: &str,
    x: &str,
    patch: usize,
    d: usize,
) -> Result<String> {
    let conv = p.conv(key, d, 3, patch, 1, true)?;
    let spec = crate::model::onnx_build::ConvSpec::new(patch, patch, 0);
    let y = b.conv(key, x, &conv, &spec);
    let y = b.reshape(&y, &[0, 0, -1]);
    Ok(b.transpose(&y, &[0, 2, 1]))
}

/// Patches per side of an input side `side` cut into `patch`-pixel patches (random weights:
/// any side ≥ patch; the remainder is dropped, as PyTorch's strided convolution does).
pub fn patches(side: usize, patch: usize) -> Result<usize> {
    ensure!(
        side >= patch,
        "the input side {side} is smaller than the {patch}-pixel patch"
    );
    Ok(side / patch)
}
