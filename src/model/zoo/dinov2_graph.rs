//! The ONNX graph of [`super::dinov2`]: tokens, blocks with LayerScale, outputs.

use super::dinov2::*;
use super::dinov2_pos::resize_pos_embed;
use super::tblocks::{array, attention, filled, layer_norm, linear, mlp, patch_embed};
use super::tblocks::{Encoder, TransformerOptions, INIT_STD};
use super::{BuiltModel, Params};
use crate::model::onnx_build::{Builder, InputShape, LinearRef, OUTPUT_NAME};
use crate::model::{Fit, FitChoice, ModelCard, OutputKind, Preprocess};
use anyhow::{ensure, Context, Result};
use tract_onnx::pb::ModelProto;

/// Builds `arch` for `size` (height, width: multiples of 14) from `p` (random weights, or a
/// state dict checked strictly under its prefix, `opts.prefix` when set).
pub fn build_dinov2(
    arch: DinoArch,
    p: &mut Params,
    size: (usize, usize),
    t: &TransformerOptions,
    opts: &DinoOptions,
) -> Result<BuiltModel> {
    let name = arch.name();
    let (fit, size) = match opts.fit {
        FitChoice::Resize => (Fit::Resize, size),
        FitChoice::Round => Fit::round(size, PATCH)?,
    };
    ensure!(
        size.0 >= PATCH
            && size.1 >= PATCH
            && size.0.is_multiple_of(PATCH)
            && size.1.is_multiple_of(PATCH),
        "{name} takes inputs whose sides are multiples of {PATCH} (got {}×{}); the nearest are \
         {}, or --fit round resizes to them after the size given, as MegaLoc does",
        size.0,
        size.1,
        nearest(size)
    );
    ensure!(
        t.frames.is_none() && !t.seqpool,
        "--frames and --seqpool do not apply to {name}"
    );
    let e = arch.encoder().with(t, arch.encoder().blocks)?;
    let grid_hw = (size.0 / PATCH, size.1 / PATCH);
    let (regs, swiglu) = (arch.register_count(), arch.swiglu());
    let grid = checked_grid(arch, p, &e, t, opts)?;
    let d = e.dim;
    let mut b = Builder::new(
        "dinov2",
        InputShape::nchw(None, 3, Some(size.0), Some(size.1)),
    );
    let mut x = tokens(&mut b, p, d, grid, grid_hw, regs)?;
    for i in 0..e.blocks {
        x = block(&mut b, p, &format!("blocks.{i}"), &x, &e, swiglu)?;
    }
    // Read even when skipped, so that a checkpoint without it is refused all the same.
    let norm = layer_norm(&mut b, p, "norm", d, e.eps)?;
    if !opts.skip_final_norm {
        x = b.apply_layer_norm(&x, &norm);
    }
    let (cls, output) = outputs(&mut b, &x, opts.output, d, regs, grid_hw);
    let mut model = b.finish();
    if let (DinoOutput::Both, Some(c)) = (opts.output, &cls) {
        add_output(&mut model, c, CLS_OUTPUT, d);
    }
    // Unused in the graph when not wanted: the norm's initializers are dropped.
    if opts.skip_final_norm {
        let g = model.graph.as_mut().expect("a finished model has a graph");
        g.initializer.retain(|t| !t.name.starts_with("norm."));
    }
    let card = ModelCard {
        name,
        preprocess: Preprocess {
            height: size.0,
            width: size.1,
            fit,
            ..Default::default()
        },
        output,
        channels: Some(d),
        stride: (output == OutputKind::FeatureMap).then_some(PATCH),
        provenance: None,
        weights_sha256: None,
        transformer: None,
    };
    Ok(BuiltModel { model, card })
}

/// The side of the checkpoint's square position grid ([`GRID`] for random weights), after
/// checking its tensors strictly under the prefix (`opts.prefix` when set).
fn checked_grid(
    arch: DinoArch,
    p: &mut Params,
    e: &Encoder,
    t: &TransformerOptions,
    opts: &DinoOptions,
) -> Result<usize> {
    let mut grid = GRID;
    if let Params::Loaded { sd, prefix } = p {
        if let Some(pre) = &opts.prefix {
            *prefix = pre.clone();
        }
        if let Some(pos) = sd.get(&format!("{prefix}pos_embed")) {
            grid = pos_grid(&pos.shape).with_context(|| format!("{prefix}pos_embed"))?;
        }
        let cut = t.blocks.filter(|&n| n < arch.encoder().blocks);
        let expected = expected_tensors(e, arch.register_count(), grid, arch.swiglu());
        check_strict(sd, prefix, &expected, cut)
            .with_context(|| format!("loading {}", arch.name()))?;
    }
    Ok(grid)
}

/// The tokens entering the first block: the class token, then the registers (if any),
/// then the patch embeddings, with the position embedding (resized from `grid` to the
/// input's `gh × gw` patches) added to the class token and the patches.
fn tokens(
    b: &mut Builder,
    p: &mut Params,
    d: usize,
    grid: usize,
    (gh, gw): (usize, usize),
    regs: usize,
) -> Result<String> {
    let np = gh * gw;
    let x = b.input_name();
    let x = patch_embed(b, p, "patch_embed.proj", &x, PATCH, d)?;
    let cls = array(p, "cls_token", &[1, 1, d], INIT_STD)?;
    let cls = b.initializer("cls_token", &[1, 1, d], cls);
    let cls = b.batch_token(&cls, &x, d);
    let x = b.concat(&[&cls, &x], 1);
    let pos = array(p, "pos_embed", &[1, 1 + grid * grid, d], INIT_STD)?;
    let pos = resize_pos_embed(&pos, grid, d, (gh, gw))?;
    let pos = b.initializer("pos_embed", &[1, 1 + np, d], pos);
    let mut x = b.add(&x, &pos);
    if regs > 0 {
        let r = array(p, "register_tokens", &[1, regs, d], INIT_STD)?;
        let r = b.initializer("register_tokens", &[1, regs, d], r);
        let r = batch_tokens(b, &r, &x, regs, d);
        let (c, rest) = (b.slice(&x, 1, 0, 1), b.slice(&x, 1, 1, 1 + np as i64));
        x = b.concat(&[&c, &r, &rest], 1);
    }
    Ok(x)
}

/// The graph's output from the final tokens `x`: the patch map `N×D×gh×gw`, or the class
/// token `N×D` for [`DinoOutput::ClassToken`]; also the class token itself (`None` for the
/// patch map alone), which [`DinoOutput::Both`] adds as a second output.
fn outputs(
    b: &mut Builder,
    x: &str,
    output: DinoOutput,
    d: usize,
    regs: usize,
    (gh, gw): (usize, usize),
) -> (Option<String>, OutputKind) {
    let first = 1 + regs as i64;
    let cls = match output {
        DinoOutput::PatchMap => None,
        _ => {
            let c = b.slice(x, 1, 0, 1);
            Some(b.reshape(&c, &[0, d as i64]))
        }
    };
    let kind = match (output, &cls) {
        (DinoOutput::ClassToken, Some(c)) => {
            b.output_2d(c, Some(d));
            OutputKind::Descriptor
        }
        _ => {
            let t = b.slice(x, 1, first, first + (gh * gw) as i64);
            let t = b.transpose(&t, &[0, 2, 1]);
            let map = b.reshape(&t, &[0, 0, gh as i64, gw as i64]);
            b.output(&map, Some(d));
            OutputKind::FeatureMap
        }
    };
    (cls, kind)
}

/// The side of a square `[1, 1 + g·g, D]` position embedding.
fn pos_grid(shape: &[usize]) -> Result<usize> {
    let n = match shape {
        [1, n, _] if *n > 1 => n - 1,
        _ => anyhow::bail!("position embedding of shape {shape:?}, expected [1, 1 + g·g, D]"),
    };
    let g = (n as f64).sqrt().round() as usize;
    ensure!(
        g * g == n,
        "{n} position tokens (besides the class token's) are not a square grid"
    );
    Ok(g)
}

/// The multiples of 14 nearest to `size`, for the error message.
fn nearest((h, w): (usize, usize)) -> String {
    let r = |s: usize| ((s + PATCH / 2) / PATCH).max(1) * PATCH;
    format!("{}×{}", r(h), r(w))
}

/// A learned `[1, n, D]` token block broadcast to `[B, n, D]`, `B` the batch of `like`.
fn batch_tokens(b: &mut Builder, tokens: &str, like: &str, n: usize, d: usize) -> String {
    let shape = b.node("Shape", "shape", &[like], vec![]);
    let batch = b.slice(&shape, 0, 0, 1);
    let rest = b.const_i64("tokens_shape", &[n as i64, d as i64]);
    let target = b.concat(&[&batch, &rest], 0);
    b.node("Expand", "expand", &[tokens, &target], vec![])
}

/// `x ⊙ gamma` with LayerScale `key` (`[D]`, 1.0 at random: DINOv2's `init_values`).
fn layer_scale(b: &mut Builder, p: &mut Params, key: &str, x: &str, d: usize) -> Result<String> {
    let g = filled(p, key, &[d], 1.0)?;
    let g = b.initializer(key, &[d], g);
    Ok(b.binary("Mul", x, &g))
}

/// One DINOv2 block `pre`: `x + ls1(attn(norm1 x))`, then `x + ls2(ffn(norm2 x))`.
fn block(
    b: &mut Builder,
    p: &mut Params,
    pre: &str,
    x: &str,
    e: &Encoder,
    swiglu: bool,
) -> Result<String> {
    let n1 = layer_norm(b, p, &format!("{pre}.norm1"), e.dim, e.eps)?;
    let keys = (format!("{pre}.attn.qkv"), format!("{pre}.attn.proj"));
    let a = attention(b, p, (&keys.0, &keys.1), e)?;
    let h = b.apply_layer_norm(x, &n1);
    let h = b.attention(&h, &a);
    let h = layer_scale(b, p, &format!("{pre}.ls1.gamma"), &h, e.dim)?;
    let x = b.add(x, &h);
    let n2 = layer_norm(b, p, &format!("{pre}.norm2"), e.dim, e.eps)?;
    let h = b.apply_layer_norm(&x, &n2);
    let h = match swiglu {
        false => {
            let keys = (format!("{pre}.mlp.fc1"), format!("{pre}.mlp.fc2"));
            let (fc1, fc2) = mlp(b, p, (&keys.0, &keys.1), e)?;
            b.mlp(&h, &fc1, &fc2)
        }
        true => swiglu_ffn(b, p, &format!("{pre}.mlp"), &h, e)?,
    };
    let h = layer_scale(b, p, &format!("{pre}.ls2.gamma"), &h, e.dim)?;
    Ok(b.add(&x, &h))
}

/// SwiGLU `pre`: `w3(silu(x1) ⊙ x2)`, `x1, x2` the two halves of `w12(x)` (split here
/// into two linear layers).
fn swiglu_ffn(b: &mut Builder, p: &mut Params, pre: &str, x: &str, e: &Encoder) -> Result<String> {
    let (d, h) = (e.dim, swiglu_hidden(e.hidden));
    let w = array(p, &format!("{pre}.w12.weight"), &[2 * h, d], INIT_STD)?;
    let bias = filled(p, &format!("{pre}.w12.bias"), &[2 * h], 0.0)?;
    let mut half = |i: usize| -> LinearRef {
        let rows = &w[i * h * d..(i + 1) * h * d];
        let bv = bias[i * h..(i + 1) * h].to_vec();
        b.linear_weights(&format!("{pre}.w12.{i}"), rows, Some(bv), [h, d])
    };
    let (l1, l2) = (half(0), half(1));
    let w3 = linear(b, p, &format!("{pre}.w3"), [d, h], true)?;
    let x1 = b.apply_linear(x, &l1);
    let x2 = b.apply_linear(x, &l2);
    let s = b.node("Sigmoid", "sigmoid", &[&x1], vec![]);
    let silu = b.binary("Mul", &x1, &s);
    let hidden = b.binary("Mul", &silu, &x2);
    Ok(b.apply_linear(&hidden, &w3))
}

/// Declares the value `x` (`N×d`) a second graph output `name`.
fn add_output(model: &mut ModelProto, x: &str, name: &str, d: usize) {
    use tract_onnx::pb::tensor_shape_proto::{dimension::Value, Dimension};
    use tract_onnx::pb::{type_proto, TensorShapeProto, TypeProto, ValueInfoProto};
    let g = model.graph.as_mut().expect("a finished model has a graph");
    for n in &mut g.node {
        for v in n.output.iter_mut().chain(n.input.iter_mut()) {
            if v == x {
                *v = name.into();
            }
        }
    }
    let dims = [Value::DimParam("N".into()), Value::DimValue(d as i64)];
    let dim = dims
        .into_iter()
        .map(|v| Dimension {
            value: Some(v),
            ..Default::default()
        })
        .collect();
    let tensor = type_proto::Tensor {
        elem_type: 1, // FLOAT
        shape: Some(TensorShapeProto { dim }),
    };
    g.output.push(ValueInfoProto {
        name: name.into(),
        r#type: Some(TypeProto {
            value: Some(type_proto::Value::TensorType(tensor)),
            ..Default::default()
        }),
        ..Default::default()
    });
    debug_assert_eq!(g.output[0].name, OUTPUT_NAME);
}
