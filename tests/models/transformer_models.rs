//! Transformer backbones (issue #24): the full-size ViT-B/16, TimeSformer-B and CCT-14/7x2 graphs
//! against their published parameter counts and multiply-adds, the counts of truncated
//! variants, checkpoints with the original repositories' names landing in the graph, and
//! the sidecar's `clip` field.

use vgloc::model::info::proto_info;
use vgloc::model::pth::{StateDict, Tensor};
use vgloc::model::zoo::tblocks::TransformerOptions;
use vgloc::model::zoo::{self, cct, timesformer, vit, Arch, BuildOptions, Params};
use vgloc::model::{ModelCard, TransformerOutput};
use vgloc::rng::Rng;

fn build(arch: &str, size: usize, t: TransformerOptions) -> zoo::BuiltModel {
    let opts = BuildOptions {
        size: Some((size, size)),
        seed: 1,
        transformer: t,
        ..Default::default()
    };
    zoo::build(arch.parse::<Arch>().unwrap(), &opts).unwrap()
}

/// `got` within `tol` (relative) of `want`.
fn near(got: f64, want: f64, tol: f64) -> bool {
    (got / want - 1.0).abs() <= tol
}

#[test]
fn full_size_models_have_the_published_parameters_and_multiply_adds() {
    // (arch, side, frames, published M params with the head, head params, published
    // G multiply-adds per image / clip, our exact graph count, G multiply-adds the
    // published figure has and our graph does not: TimeSformer's output is the class
    // token, so the last block's MLP over the 196·8 patch tokens is dead code, pruned by
    // the runtimes (PyTorch, which the published count measured, runs it)).
    let vit_e = vit::VIT_B16;
    let ts_e = vit::VIT_B16;
    let cct_e = cct::CCT_14;
    let cases = [
        (
            "vit-b16",
            224,
            None,
            86.6,
            vit::HEAD_PARAMS,
            17.6,
            vit::vit_params(&vit_e, 196),
            0.0,
        ),
        (
            "timesformer-b16",
            224,
            Some(8),
            121.4,
            timesformer::HEAD_PARAMS,
            // 0.59 TFLOPs for 3 spatial views of one 8-frame clip.
            590.0 / 3.0,
            timesformer::timesformer_params(&ts_e, 196, 8),
            2.0 * 196.0 * 8.0 * 768.0 * 3072.0 / 1e9,
        ),
        (
            "cct-14-7x2",
            224,
            None,
            22.36,
            cct::HEAD_PARAMS,
            5.53,
            cct::cct_params(&cct_e, 196),
            0.0,
        ),
        (
            "cct-14-7x2",
            384,
            None,
            22.51,
            cct::HEAD_PARAMS,
            18.63,
            cct::cct_params(&cct_e, 576),
            0.0,
        ),
    ];
    for (arch, side, frames, params_m, head, gmacs, exact, dead) in cases {
        let t = TransformerOptions {
            frames,
            ..Default::default()
        };
        let built = build(arch, side, t);
        let info = proto_info(&built.model, None).unwrap();
        assert_eq!(info.params as usize, exact, "{arch} {side}");
        let with_head = (info.params as usize + head) as f64 / 1e6;
        assert!(
            near(with_head, params_m, 0.005),
            "{arch} {side}: {with_head:.3} M (+ head) vs published {params_m} M"
        );
        let macs = info.flops as f64 / 2e9;
        assert!(
            near(macs + dead, gmacs, 0.01),
            "{arch} {side}: {macs:.2} G multiply-adds (+ {dead:.2} pruned) vs published {gmacs:.2}"
        );
        assert!(
            info.flops_by_op["matmul"] > 0,
            "{arch}: {:?}",
            info.flops_by_op
        );
        println!(
            "{arch} {side}: {:.2} M params in the graph (+ head {:.2} M = {with_head:.2} M; published {params_m}), {:.2} GFLOPs = {macs:.2} G MACs (published {gmacs:.2})",
            info.params as f64 / 1e6,
            head as f64 / 1e6,
            info.flops as f64 / 1e9
        );
    }
}

#[test]
fn truncated_and_small_variants_count_what_they_keep() {
    for blocks in [12, 10, 8] {
        let t = TransformerOptions {
            blocks: Some(blocks),
            width: Some(48),
            heads: Some(4),
            ..Default::default()
        };
        let built = build("timesformer-b16", 32, t);
        let e = vit::VIT_B16.with(&t, 64).unwrap();
        let info = proto_info(&built.model, None).unwrap();
        assert_eq!(
            info.params as usize,
            timesformer::timesformer_params(&e, 4, timesformer::DEFAULT_FRAMES)
        );
        assert_eq!(info.input_shape, [1, 3, 3, 32, 32]);
        assert_eq!(info.output_shape, [1, 48]);
    }
    let e = zoo::build(
        "resnet18-conv4".parse::<Arch>().unwrap(),
        &BuildOptions {
            transformer: TransformerOptions {
                blocks: Some(2),
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("transformer backbones"), "{e}");
    let opts = BuildOptions {
        size: Some((32, 32)),
        transformer: TransformerOptions {
            width: Some(30),
            heads: Some(4),
            ..Default::default()
        },
        ..Default::default()
    };
    let e = zoo::build(Arch::Vit, &opts).unwrap_err().to_string();
    assert!(e.contains("multiple of the 4 heads"), "{e}");
}

/// A state dict of random tensors under `keys` (name, shape), each key prefixed.
fn state_dict(prefix: &str, keys: &[(String, Vec<usize>)]) -> StateDict {
    let mut rng = Rng::new(5);
    keys.iter()
        .map(|(k, shape)| {
            let n = shape.iter().product();
            let data = (0..n).map(|_| rng.normal()).collect();
            (format!("{prefix}{k}"), Tensor::new(shape.clone(), data))
        })
        .collect()
}

/// Float values of the graph initializer `name`, with its dims.
fn init(model: &tract_onnx::pb::ModelProto, name: &str) -> (Vec<i64>, Vec<f32>) {
    let graph = model.graph.as_ref().unwrap();
    let t = graph.initializer.iter().find(|t| t.name == name);
    let t = t.unwrap_or_else(|| panic!("no initializer {name}"));
    let v = t
        .raw_data
        .chunks(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()));
    (t.dims.clone(), v.collect())
}

/// `[rows, cols]` row-major → `[cols, rows]`.
fn transposed(v: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    (0..cols * rows)
        .map(|i| v[(i % rows) * cols + i / rows])
        .collect()
}

/// timm / TimeSformer ViT block keys of width `d`, MLP `4d`.
fn vit_block_keys(pre: &str, d: usize, temporal: bool) -> Vec<(String, Vec<usize>)> {
    let mut k = vec![];
    let mut put = |name: &str, shape: Vec<usize>| k.push((format!("{pre}.{name}"), shape));
    let attention = |put: &mut dyn FnMut(&str, Vec<usize>), a: &str| {
        put(&format!("{a}.qkv.weight"), vec![3 * d, d]);
        put(&format!("{a}.qkv.bias"), vec![3 * d]);
        put(&format!("{a}.proj.weight"), vec![d, d]);
        put(&format!("{a}.proj.bias"), vec![d]);
    };
    for n in ["norm1", "norm2"] {
        put(&format!("{n}.weight"), vec![d]);
        put(&format!("{n}.bias"), vec![d]);
    }
    attention(&mut put, "attn");
    if temporal {
        put("temporal_norm1.weight", vec![d]);
        put("temporal_norm1.bias", vec![d]);
        attention(&mut put, "temporal_attn");
        put("temporal_fc.weight", vec![d, d]);
        put("temporal_fc.bias", vec![d]);
    }
    put("mlp.fc1.weight", vec![4 * d, d]);
    put("mlp.fc1.bias", vec![4 * d]);
    put("mlp.fc2.weight", vec![d, 4 * d]);
    put("mlp.fc2.bias", vec![d]);
    k
}

fn vit_keys(d: usize, patches: usize, temporal: bool) -> Vec<(String, Vec<usize>)> {
    let mut k = vec![
        ("patch_embed.proj.weight".to_string(), vec![d, 3, 16, 16]),
        ("patch_embed.proj.bias".into(), vec![d]),
        ("cls_token".into(), vec![1, 1, d]),
        ("pos_embed".into(), vec![1, patches + 1, d]),
        ("norm.weight".into(), vec![d]),
        ("norm.bias".into(), vec![d]),
        ("head.weight".into(), vec![10, d]),
        ("head.bias".into(), vec![10]),
    ];
    if temporal {
        k.push(("time_embed".into(), vec![1, 8, d]));
    }
    for i in 0..2 {
        k.extend(vit_block_keys(&format!("blocks.{i}"), d, temporal));
    }
    k
}

const SMALL: TransformerOptions = TransformerOptions {
    blocks: Some(2),
    frames: None,
    width: Some(32),
    heads: Some(2),
    seqpool: false,
};

#[test]
fn checkpoints_with_the_original_names_land_in_the_graph() {
    // timm's ViT names under DataParallel's `module.`.
    let sd = state_dict("module.", &vit_keys(32, 4, false));
    let built = vit::build_vit(&mut Params::from_state_dict(&sd), (32, 32), &SMALL).unwrap();
    let w = &sd["module.blocks.1.mlp.fc1.weight"].data;
    assert_eq!(
        init(&built.model, "blocks.1.mlp.fc1.weight_t"),
        (vec![32, 128], transposed(w, 128, 32))
    );
    // The query rows of qkv, scaled by 1/sqrt(head size 16); the value bias unscaled.
    let qkv = &sd["module.blocks.0.attn.qkv.weight"].data;
    let q: Vec<f32> = qkv[..32 * 32].iter().map(|v| v * 0.25).collect();
    assert_eq!(
        init(&built.model, "blocks.0.attn.qkv.q.weight_t").1,
        transposed(&q, 32, 32)
    );
    let bias = &sd["module.blocks.0.attn.qkv.bias"].data;
    assert_eq!(init(&built.model, "blocks.0.attn.qkv.v.bias").1, bias[64..]);
    assert_eq!(
        init(&built.model, "pos_embed").1,
        sd["module.pos_embed"].data
    );
    // A missing key and a wrong shape are named.
    let mut bad = sd.clone();
    bad.remove("module.blocks.1.norm2.bias");
    let e = vit::build_vit(&mut Params::from_state_dict(&bad), (32, 32), &SMALL).unwrap_err();
    assert!(e.to_string().contains("module.blocks.1.norm2.bias"), "{e}");
    let e = vit::build_vit(&mut Params::from_state_dict(&sd), (48, 48), &SMALL).unwrap_err();
    assert!(e.to_string().contains("[1, 10, 32]"), "{e}");

    // TimeSformer under the original wrapper's `model.`: an 8-frame time embedding is
    // resized to 3 frames by nearest neighbour (frames 0, 2 and 5).
    let sd = state_dict("model.", &vit_keys(32, 4, true));
    let t = TransformerOptions {
        frames: Some(3),
        ..SMALL
    };
    let built =
        timesformer::build_timesformer(&mut Params::from_state_dict(&sd), (32, 32), &t).unwrap();
    let te = &sd["model.time_embed"].data;
    let want: Vec<f32> = [0, 2, 5]
        .iter()
        .flat_map(|&f| te[f * 32..(f + 1) * 32].to_vec())
        .collect();
    assert_eq!(init(&built.model, "time_embed"), (vec![1, 3, 1, 32], want));
    let w = &sd["model.blocks.1.temporal_fc.weight"].data;
    assert_eq!(
        init(&built.model, "blocks.1.temporal_fc.weight_t").1,
        transposed(w, 32, 32)
    );
    assert_eq!(built.card.transformer.unwrap().clip_frames(), Some(3));

    // CCT's names (no qkv bias, MLP ratio 3, SeqPool).
    let mut k = vec![
        (
            "tokenizer.conv_layers.0.0.weight".to_string(),
            vec![64, 3, 7, 7],
        ),
        (
            "tokenizer.conv_layers.1.0.weight".into(),
            vec![32, 64, 7, 7],
        ),
        ("classifier.positional_emb".into(), vec![1, 4, 32]),
        ("classifier.norm.weight".into(), vec![32]),
        ("classifier.norm.bias".into(), vec![32]),
        ("classifier.attention_pool.weight".into(), vec![1, 32]),
        ("classifier.attention_pool.bias".into(), vec![1]),
    ];
    for i in 0..2 {
        let b = |s: &str| format!("classifier.blocks.{i}.{s}");
        k.extend([
            (b("pre_norm.weight"), vec![32]),
            (b("pre_norm.bias"), vec![32]),
            (b("self_attn.qkv.weight"), vec![96, 32]),
            (b("self_attn.proj.weight"), vec![32, 32]),
            (b("self_attn.proj.bias"), vec![32]),
            (b("linear1.weight"), vec![96, 32]),
            (b("linear1.bias"), vec![96]),
            (b("norm1.weight"), vec![32]),
            (b("norm1.bias"), vec![32]),
            (b("linear2.weight"), vec![32, 96]),
            (b("linear2.bias"), vec![32]),
        ]);
    }
    let sd = state_dict("", &k);
    let t = TransformerOptions {
        seqpool: true,
        ..SMALL
    };
    let built = cct::build_cct(&mut Params::from_state_dict(&sd), (32, 32), &t).unwrap();
    let w = &sd["classifier.blocks.1.linear2.weight"].data;
    assert_eq!(
        init(&built.model, "classifier.blocks.1.linear2.weight_t").1,
        transposed(w, 32, 96)
    );
    assert_eq!(
        init(&built.model, "tokenizer.conv_layers.1.0.weight").1,
        sd["tokenizer.conv_layers.1.0.weight"].data
    );
    assert!(
        built.card.transformer.is_none(),
        "SeqPool gives an image descriptor"
    );
}

#[test]
fn the_sidecar_says_what_a_transformer_is_and_old_sidecars_still_load() {
    let dir = std::env::temp_dir().join(format!("vgloc-transformer-card-{}", std::process::id()));
    let built = build("cct-14-7x2", 32, SMALL);
    let path = built.save(&dir).unwrap();
    let card = ModelCard::load_for(&path).unwrap().unwrap();
    let spec = card.transformer.unwrap();
    assert_eq!(
        (spec.output, spec.tokens, spec.frames),
        (TransformerOutput::FrameTokens, Some(4), None)
    );
    let text = std::fs::read_to_string(path.with_extension("json")).unwrap();
    assert!(
        text.contains("\"clip\"") && text.contains("\"tokens\""),
        "{text}"
    );
    // A sidecar without the field (every older one) is an image model.
    let old = r#"{"name":"x","preprocess":{"height":8,"width":8,"mean":[0,0,0],"std":[1,1,1]}}"#;
    assert_eq!(ModelCard::parse(old).unwrap().transformer, None);
    // A whole-clip model without its frame count is refused with the reason.
    let bad = old.replace("}}", "},\"clip\":{\"output\":\"descriptor\"}}");
    let e = format!("{:#}", ModelCard::parse(&bad).unwrap_err());
    assert!(e.contains("clip.frames"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
