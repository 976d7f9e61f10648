//! CCT-14/7x2 (Hassani et al. 2021, Compact Convolutional Transformer) as a per-frame
//! tokens backbone: a convolutional tokenizer of two 7×7 stride-2 convolutions (3 → 64 →
//! 384, no bias), each followed by ReLU and a 3×3 stride-2 max pool (stride 16 in all); a
//! learned position embedding; 14 blocks of 6-head attention and a 1152-wide GELU MLP with
//! CCT's norm order (`x + attn(pre_norm(x))`, then `norm1`, then `x + mlp(x)`); the final
//! layer norm. The output is the `N×T×384` tokens (T = (side / 16)², 196 at 224, 576 at 384)
//! or, with `seqpool`, CCT's SeqPool (`N×384`, a single-image descriptor).
//!
//! Weights: the original repository's names (`tokenizer.conv_layers.i.0`,
//! `classifier.positional_emb`, `classifier.blocks.i.{pre_norm,self_attn.qkv,
//! self_attn.proj,linear1,norm1,linear2}`, `classifier.norm`, `classifier.attention_pool`).
//! The ImageNet classifier `classifier.fc` (384 → 1000) is not in the graph.

use super::tblocks::{array, attention, layer_norm, linear, mlp, Encoder, TransformerOptions};
use super::{BuiltModel, Params};
use crate::model::onnx_build::{Builder, ConvSpec, InputShape, Padding};
use crate::model::{ModelCard, OutputKind, Preprocess, TransformerSpec};
use anyhow::{ensure, Result};

/// The published CCT-14/7x2 geometry.
pub const CCT_14: Encoder = Encoder {
    dim: 384,
    heads: 6,
    hidden: 1152,
    blocks: 14,
    eps: 1e-5,
    qkv_bias: false,
};

/// Channels between the two tokenizer convolutions.
pub const TOKENIZER_PLANES: usize = 64;

/// Parameters of the ImageNet classifier the published 22.36 M includes (384 → 1000).
pub const HEAD_PARAMS: usize = 384 * 1000 + 1000;

/// Standard deviation of CCT's random position embedding.
const POS_STD: f32 = 0.2;

/// Output side of one tokenizer stage (conv 7/2/3, then max pool 3/2/1).
fn stage(side: usize) -> usize {
    let conv = (side + 2 * 3 - 7) / 2 + 1;
    (conv + 2 - 3) / 2 + 1
}

/// Tokens per frame at `size`.
pub fn cct_tokens(size: (usize, usize)) -> usize {
    stage(stage(size.0)) * stage(stage(size.1))
}

/// Builds CCT-14/7x2 at `size` (default 224×224; the published models are 224 and 384).
pub fn build_cct(
    p: &mut Params,
    size: (usize, usize),
    opts: &TransformerOptions,
) -> Result<BuiltModel> {
    ensure!(
        size.0 >= 8 && size.1 >= 8,
        "CCT needs an input of at least 8×8 (got {}×{})",
        size.0,
        size.1
    );
    let e = CCT_14.with(opts, 64)?;
    let t = cct_tokens(size);
    let mut b = Builder::new("cct", InputShape::nchw(None, 3, Some(size.0), Some(size.1)));
    let mut x = b.input_name();
    for (i, (inp, out)) in [(3, TOKENIZER_PLANES), (TOKENIZER_PLANES, e.dim)]
        .into_iter()
        .enumerate()
    {
        let key = format!("tokenizer.conv_layers.{i}.0");
        let conv = p.conv(&key, out, inp, 7, 1, false)?;
        let y = b.conv(&key, &x, &conv, &ConvSpec::new(7, 2, 3));
        let y = b.relu(&y);
        x = b.max_pool(&y, 3, 2, Padding::Explicit([1; 4]));
    }
    let x = b.reshape(&x, &[0, 0, -1]);
    let x = b.transpose(&x, &[0, 2, 1]); // [B, T, D]
    let pos = array(p, "classifier.positional_emb", &[1, t, e.dim], POS_STD)?;
    let pos = b.initializer("classifier.positional_emb", &[1, t, e.dim], pos);
    let mut x = b.add(&x, &pos);
    for i in 0..e.blocks {
        let k = |s: &str| format!("classifier.blocks.{i}.{s}");
        let pre = layer_norm(&mut b, p, &k("pre_norm"), e.dim, e.eps)?;
        let keys = (k("self_attn.qkv"), k("self_attn.proj"));
        let a = attention(&mut b, p, (&keys.0, &keys.1), &e)?;
        let n1 = layer_norm(&mut b, p, &k("norm1"), e.dim, e.eps)?;
        let (l1, l2) = mlp(&mut b, p, (&k("linear1"), &k("linear2")), &e)?;
        let h = b.apply_layer_norm(&x, &pre);
        let h = b.attention(&h, &a);
        let y = b.add(&x, &h);
        let y = b.apply_layer_norm(&y, &n1);
        let h = b.mlp(&y, &l1, &l2);
        x = b.add(&y, &h);
    }
    let norm = layer_norm(&mut b, p, "classifier.norm", e.dim, e.eps)?;
    let x = b.apply_layer_norm(&x, &norm);
    let (output, transformer) = if opts.seqpool {
        let pool = linear(&mut b, p, "classifier.attention_pool", [1, e.dim], true)?;
        let y = b.seq_pool(&x, &pool, e.dim);
        b.output_2d(&y, Some(e.dim));
        (OutputKind::Descriptor, None)
    } else {
        b.output_3d(&x, Some(t), Some(e.dim));
        (
            OutputKind::FeatureMap,
            Some(TransformerSpec::frame_tokens(t)),
        )
    };
    let card = ModelCard {
        name: "cct-14-7x2".into(),
        preprocess: Preprocess {
            height: size.0,
            width: size.1,
            ..Default::default()
        },
        output,
        channels: Some(e.dim),
        stride: Some(16),
        provenance: None,
        weights_sha256: None,
        transformer,
    };
    Ok(BuiltModel {
        model: b.finish(),
        card,
    })
}

/// Parameters of the built graph (tokens output) for `e` at `t` tokens (no SeqPool, no
/// classifier).
pub fn cct_params(e: &Encoder, t: usize) -> usize {
    let tokenizer = TOKENIZER_PLANES * 3 * 49 + e.dim * TOKENIZER_PLANES * 49;
    tokenizer + t * e.dim + e.blocks * e.block_params() + 2 * e.dim
}
