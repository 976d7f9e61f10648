//! ViT-B/16 (Dosovitskiy et al. 2021; timm's `vit_base_patch16_224`) as a per-frame tokens
//! backbone: 16×16 patches → 768-wide tokens, a class token and learned position
//! embeddings, 12 pre-norm blocks of 12-head attention and a 3072-wide GELU MLP, the final
//! layer norm. The output is the patch tokens `N×P×768` (the class token is dropped: the
//! thesis' SeqVLAD takes every token but the CLS), handed on as local features.
//!
//! Weights: timm names (`patch_embed.proj`, `cls_token`, `pos_embed`, `blocks.i.*`, `norm`);
//! the classifier `head` is not in the graph (86.57 M parameters with it, 85.80 M without).

use super::tblocks::{array, layer_norm, patch_embed, patches, vit_block, Encoder};
use super::tblocks::{TransformerOptions, INIT_STD};
use super::{BuiltModel, Params};
use crate::model::onnx_build::{Builder, InputShape};
use crate::model::{ModelCard, OutputKind, Preprocess, TransformerSpec};
use anyhow::Result;

/// The published ViT-B/16 geometry.
pub const VIT_B16: Encoder = Encoder {
    dim: 768,
    heads: 12,
    hidden: 3072,
    blocks: 12,
    eps: 1e-6,
    qkv_bias: true,
};

/// Patch side of ViT-B/16.
pub const PATCH: usize = 16;

/// Parameters of the ImageNet classifier head the published count includes (768 → 1000).
pub const HEAD_PARAMS: usize = 768 * 1000 + 1000;

/// Builds ViT-B/16 at `size` (height, width; default 224×224).
pub fn build_vit(
    p: &mut Params,
    size: (usize, usize),
    opts: &TransformerOptions,
) -> Result<BuiltModel> {
    let e = VIT_B16.with(opts, 64)?;
    let (gh, gw) = (patches(size.0, PATCH)?, patches(size.1, PATCH)?);
    let np = gh * gw;
    let mut b = Builder::new("vit", InputShape::nchw(None, 3, Some(size.0), Some(size.1)));
    let x = b.input_name();
    let x = patch_embed(&mut b, p, "patch_embed.proj", &x, PATCH, e.dim)?;
    let cls = array(p, "cls_token", &[1, 1, e.dim], INIT_STD)?;
    let cls = b.initializer("cls_token", &[1, 1, e.dim], cls);
    let pos = array(p, "pos_embed", &[1, np + 1, e.dim], INIT_STD)?;
    let pos = b.initializer("pos_embed", &[1, np + 1, e.dim], pos);
    let cls = b.batch_token(&cls, &x, e.dim);
    let x = b.concat(&[&cls, &x], 1);
    let mut x = b.add(&x, &pos);
    for i in 0..e.blocks {
        x = vit_block(&mut b, p, &format!("blocks.{i}"), &x, &e)?;
    }
    let norm = layer_norm(&mut b, p, "norm", e.dim, e.eps)?;
    let x = b.apply_layer_norm(&x, &norm);
    let x = b.slice(&x, 1, 1, (np + 1) as i64);
    b.output_3d(&x, Some(np), Some(e.dim));
    let card = ModelCard {
        name: "vit-b16".into(),
        preprocess: Preprocess {
            height: size.0,
            width: size.1,
            // timm's vit_base_patch16_224 (augreg) normalises with mean = std = 0.5.
            mean: [0.5; 3],
            std: [0.5; 3],
            ..Default::default()
        },
        output: OutputKind::FeatureMap,
        channels: Some(e.dim),
        stride: Some(PATCH),
        provenance: None,
        weights_sha256: None,
        transformer: Some(TransformerSpec::frame_tokens(np)),
    };
    Ok(BuiltModel {
        model: b.finish(),
        card,
    })
}

/// Parameters of the built graph for `e` at `np` patches (no classifier head).
pub fn vit_params(e: &Encoder, np: usize) -> usize {
    let embed = e.dim * 3 * PATCH * PATCH + e.dim;
    embed + e.dim + (np + 1) * e.dim + e.blocks * e.block_params() + 2 * e.dim
}
