//! TimeSformer-B (Bertasius et al. 2021, divided space-time attention) as a clip descriptor
//! backbone: `N×F×3×H×W` → the final class token `N×768`.
//!
//! Each frame is cut into ViT-B/16 patch tokens with the spatial position embedding; every
//! patch then gets the time embedding of its frame. A block attends first over time (each
//! patch position with itself in the F frames: `temporal_norm1`, `temporal_attn`,
//! `temporal_fc`), then over space (each frame's patches with the class token:
//! `norm1`, `attn`; the class token's F results are averaged), then an MLP over every token
//! (`norm2`, `mlp`). Names are those of the original repository (`model.` prefix
//! accepted); a checkpoint's `time_embed` of another frame count is resized by nearest
//! neighbour, as the original does. The Kinetics-400 head (768 → 400) is not in the graph.
//!
//! Internally the patch tokens are kept as `[B, P, F, D]` (the original's `b (h w t) m`
//! order), the class token as `[B, 1, D]`. The output being the class token, the last
//! block's MLP over the patch tokens is dead code: tract and onnxruntime prune it (7.4 G
//! multiply-adds of an 8-frame clip at 224 that PyTorch, and the published 0.59 TFLOPs, do
//! run).

use super::tblocks::{array, attention, layer_norm, linear, mlp, patch_embed, patches};
use super::tblocks::{Encoder, TransformerOptions, INIT_STD};
use super::vit::{PATCH, VIT_B16};
use super::{BuiltModel, Params};
use crate::model::onnx_build::Builder;
use crate::model::{ModelCard, OutputKind, Preprocess, TransformerSpec};
use anyhow::{bail, Result};

/// Default frames per clip.
pub const DEFAULT_FRAMES: usize = 3;

/// Parameters of the Kinetics-400 head the published 121.4 M includes (768 → 400).
pub const HEAD_PARAMS: usize = 768 * 400 + 400;

/// `time_embed` `[1, frames, D]`: random, the checkpoint's, or the checkpoint's resized
/// by nearest neighbour (`src = floor(dst · T₀ / F)`, PyTorch's `nearest`).
fn time_embed(p: &mut Params, frames: usize, d: usize) -> Result<Vec<f32>> {
    let Params::Loaded { sd, prefix } = p else {
        return array(p, "time_embed", &[1, frames, d], INIT_STD);
    };
    let key = format!("{prefix}time_embed");
    let Some(t) = sd.get(&key) else {
        return array(p, "time_embed", &[1, frames, d], INIT_STD);
    };
    match t.shape.as_slice() {
        &[1, t0, dd] if dd == d && t0 > 0 => Ok((0..frames)
            .flat_map(|f| {
                let src = f * t0 / frames;
                t.data[src * d..(src + 1) * d].iter().copied()
            })
            .collect()),
        other => bail!("state dict key {key:?} has shape {other:?}, expected [1, T, {d}]"),
    }
}

/// Builds TimeSformer-B for clips of `frames` frames at `size` (default 224×224).
pub fn build_timesformer(
    p: &mut Params,
    size: (usize, usize),
    opts: &TransformerOptions,
) -> Result<BuiltModel> {
    let e = VIT_B16.with(opts, 64)?;
    let frames = opts.frames.unwrap_or(DEFAULT_FRAMES);
    if !(1..=64).contains(&frames) {
        bail!("--frames must be between 1 and 64 (got {frames})");
    }
    let (f, d) = (frames as i64, e.dim as i64);
    let np = patches(size.0, PATCH)? * patches(size.1, PATCH)?;
    let mut b = Builder::new_clip("timesformer", frames, size.0, size.1);
    let x = b.input_name();
    let x = b.reshape(&x, &[-1, 3, size.0 as i64, size.1 as i64]); // [B·F, 3, H, W]
    let x = patch_embed(&mut b, p, "patch_embed.proj", &x, PATCH, e.dim)?; // [B·F, P, D]
    let cls = array(p, "cls_token", &[1, 1, e.dim], INIT_STD)?;
    let pos = array(p, "pos_embed", &[1, np + 1, e.dim], INIT_STD)?;
    let time = time_embed(p, frames, e.dim)?;
    // The class token's position embedding is added once, before the blocks; the
    // patches' start at row 1.
    let cls = b.initializer("cls_token", &[1, 1, e.dim], cls);
    let pos_cls = b.initializer("pos_embed.cls", &[1, 1, e.dim], pos[..e.dim].to_vec());
    let pos = b.initializer("pos_embed.patches", &[1, np, e.dim], pos[e.dim..].to_vec());
    let time = b.initializer("time_embed", &[1, frames, 1, e.dim], time);
    let x = b.add(&x, &pos);
    let x = b.reshape(&x, &[-1, f, np as i64, d]); // [B, F, P, D]
    let x = b.add(&x, &time);
    let mut x = b.transpose(&x, &[0, 2, 1, 3]); // [B, P, F, D]
    let cls = b.add(&cls, &pos_cls);
    let mut cls = b.batch_token(&cls, &x, e.dim); // [B, 1, D]
    for i in 0..e.blocks {
        (cls, x) = divided_block(
            &mut b,
            p,
            &format!("blocks.{i}"),
            (&cls, &x),
            &e,
            frames,
            np,
        )?;
    }
    let norm = layer_norm(&mut b, p, "norm", e.dim, e.eps)?;
    let y = b.apply_layer_norm(&cls, &norm);
    let y = b.reshape(&y, &[-1, d]);
    b.output_2d(&y, Some(e.dim));
    let card = ModelCard {
        name: "timesformer-b16".into(),
        preprocess: Preprocess {
            height: size.0,
            width: size.1,
            mean: [0.5; 3],
            std: [0.5; 3],
            ..Default::default()
        },
        output: OutputKind::Descriptor,
        channels: Some(e.dim),
        stride: None,
        provenance: None,
        weights_sha256: None,
        transformer: Some(TransformerSpec::whole_clip(frames)),
    };
    Ok(BuiltModel {
        model: b.finish(),
        card,
    })
}

/// One divided space-time block: `(cls [B,1,D], patches [B,P,F,D])` → the same.
fn divided_block(
    b: &mut Builder,
    p: &mut Params,
    pre: &str,
    (cls, x): (&str, &str),
    e: &Encoder,
    frames: usize,
    np: usize,
) -> Result<(String, String)> {
    let (f, n, d) = (frames as i64, np as i64, e.dim as i64);
    let k = |s: &str| format!("{pre}.{s}");
    let tn = layer_norm(b, p, &k("temporal_norm1"), e.dim, e.eps)?;
    let ta = attention(b, p, (&k("temporal_attn.qkv"), &k("temporal_attn.proj")), e)?;
    let tfc = linear(b, p, &k("temporal_fc"), [e.dim, e.dim], true)?;
    let n1 = layer_norm(b, p, &k("norm1"), e.dim, e.eps)?;
    let sa = attention(b, p, (&k("attn.qkv"), &k("attn.proj")), e)?;
    let n2 = layer_norm(b, p, &k("norm2"), e.dim, e.eps)?;
    let (fc1, fc2) = mlp(b, p, (&k("mlp.fc1"), &k("mlp.fc2")), e)?;
    // Time: each patch position over the F frames.
    let xt = b.reshape(x, &[-1, f, d]); // [B·P, F, D]
    let h = b.apply_layer_norm(&xt, &tn);
    let h = b.attention(&h, &ta);
    let h = b.apply_linear(&h, &tfc);
    let h = b.reshape(&h, &[-1, n, f, d]);
    let xt = b.add(x, &h); // [B, P, F, D]
                           // Space: each frame's patches with the class token.
    let xs = b.transpose(&xt, &[0, 2, 1, 3]); // [B, F, P, D]
    let xs = b.reshape(&xs, &[-1, n, d]); // [B·F, P, D]
    let c = b.reshape(cls, &[-1, 1, 1, d]);
    let reps = b.const_i64("frames", &[1, f, 1, 1]);
    let c = b.node("Expand", "expand", &[&c, &reps], vec![]); // [B, F, 1, D]
    let c = b.reshape(&c, &[-1, 1, d]); // [B·F, 1, D]
    let xs = b.concat(&[&c, &xs], 1);
    let h = b.apply_layer_norm(&xs, &n1);
    let h = b.attention(&h, &sa); // [B·F, 1+P, D]
    let hc = b.slice(&h, 1, 0, 1);
    let hc = b.reshape(&hc, &[-1, f, d]);
    let hc = b.reduce_mean(&hc, &[1]); // [B, 1, D]
    let hp = b.slice(&h, 1, 1, n + 1);
    let hp = b.reshape(&hp, &[-1, f, n, d]);
    let hp = b.transpose(&hp, &[0, 2, 1, 3]); // [B, P, F, D]
    let cls = b.add(cls, &hc);
    let x = b.add(&xt, &hp);
    // MLP over every token (the class token and the patches share the weights); the
    // patches as `[B, P·F, D]`, a plain batched matrix product.
    let mlp_res = |b: &mut Builder, t: &str| {
        let h = b.apply_layer_norm(t, &n2);
        let h = b.mlp(&h, &fc1, &fc2);
        b.add(t, &h)
    };
    let cls = mlp_res(b, &cls);
    let x = b.reshape(&x, &[-1, n * f, d]);
    let x = mlp_res(b, &x);
    let x = b.reshape(&x, &[-1, n, f, d]);
    Ok((cls, x))
}

/// Parameters of the built graph for `e` at `np` patches and `frames` frames (no head).
pub fn timesformer_params(e: &Encoder, np: usize, frames: usize) -> usize {
    let d = e.dim;
    let temporal = 2 * d + (3 * d * d + 3 * d) + (d * d + d) + (d * d + d);
    let embed = d * 3 * PATCH * PATCH + d;
    embed + d + d + np * d + frames * d + e.blocks * (e.block_params() + temporal) + 2 * d
}
