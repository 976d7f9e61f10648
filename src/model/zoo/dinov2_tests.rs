//! Tiny DINOv2s built from a random state dict, run in tract, against a plain f64 forward
//! pass of the same tensors written here from DINOv2's `forward_features`; strict loading;
//! checkpoints written to files and read back under a prefix.

use super::*;
use crate::model::pth::{StateDict, Tensor};
use crate::model::zoo::tblocks::TransformerOptions;
use crate::model::zoo::{self, Arch, BuildOptions, Params};
use crate::rng::Rng;
use tract_onnx::pb::ModelProto;
use tract_onnx::prelude::*;

#[path = "dinov2_reference.rs"]
mod reference;
use reference::reference;

const SMALL: TransformerOptions = TransformerOptions {
    blocks: Some(2),
    frames: None,
    width: Some(32),
    heads: Some(4),
    seqpool: false,
};
/// The position grid of the tiny models (5×5, so that a 3×4 input grid is resampled).
const M: usize = 5;
const SIZE: (usize, usize) = (42, 56);

fn geometry(arch: DinoArch) -> Encoder {
    arch.encoder().with(&SMALL, 40).unwrap()
}

/// A random state dict for `arch` at [`SMALL`] under `prefix`, with a `mask_token` and,
/// under a prefix, a head tensor beside it, as SALAD's checkpoint has (without a prefix
/// every tensor is the backbone's, and a head's would be refused).
fn random_sd(arch: DinoArch, prefix: &str, seed: u64) -> StateDict {
    let e = geometry(arch);
    let mut rng = Rng::new(seed);
    let mut sd = StateDict::new();
    for (k, shape) in expected_tensors(&e, arch.register_count(), M, arch.swiglu()) {
        let n = shape.iter().product();
        let (centre, std) = match k.as_str() {
            k if k.ends_with("gamma")
                || k.ends_with("norm1.weight")
                || k.ends_with("norm.weight") =>
            {
                (1.0, 0.3)
            }
            _ => (0.0, 0.2),
        };
        let data = (0..n).map(|_| centre + std * rng.normal()).collect();
        sd.insert(format!("{prefix}{k}"), Tensor::new(shape, data));
    }
    sd.insert(
        format!("{prefix}mask_token"),
        Tensor::new(vec![1, e.dim], vec![0.0; e.dim]),
    );
    if !prefix.is_empty() {
        sd.insert("aggregator.dust_bin".into(), Tensor::new(vec![], vec![1.0]));
    }
    sd
}

fn run_tract(model: &ModelProto, x: &[f32]) -> Vec<Vec<f32>> {
    let plan = tract_onnx::onnx()
        .model_for_proto_model(model)
        .and_then(|m| m.with_input_fact(0, f32::fact([1, 3, SIZE.0, SIZE.1]).into()))
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .expect("tract loads the model");
    let input = tract_onnx::prelude::Tensor::from_shape(&[1, 3, SIZE.0, SIZE.1], x).unwrap();
    let out = plan.run(tvec!(input.into())).expect("tract runs it");
    out.iter()
        .map(|o| {
            o.to_plain_array_view::<f32>()
                .unwrap()
                .iter()
                .copied()
                .collect()
        })
        .collect()
}

fn close(got: &[f32], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    let scale = want.iter().fold(1.0f64, |a, v| a.max(v.abs()));
    let worst = got
        .iter()
        .zip(want)
        .map(|(&g, w)| (g as f64 - w).abs())
        .fold(0.0, f64::max);
    assert!(
        worst < 1e-4 * scale,
        "{what}: max |diff| {worst} (values up to {scale})"
    );
}

#[test]
fn tiny_dinov2s_in_tract_match_the_f64_forward_pass() {
    let cases = [
        ("dinov2-vitb14", "backbone.model.", false),
        ("dinov2-vits14-reg", "backbone.", true),
        ("dinov2-vitg14", "backbone.dino.", false),
        ("dinov2-vitl14-reg", "", true),
    ];
    let mut rng = Rng::new(3);
    let x: Vec<f32> = (0..3 * SIZE.0 * SIZE.1)
        .map(|_| rng.range_f32(-1.0, 1.0))
        .collect();
    for (i, (name, prefix, skip_norm)) in cases.into_iter().enumerate() {
        let arch = DinoArch::parse(name).unwrap();
        let sd = random_sd(arch, prefix, 10 + i as u64);
        let opts = DinoOptions {
            prefix: Some(prefix.into()),
            output: DinoOutput::Both,
            skip_final_norm: skip_norm,
            ..Default::default()
        };
        let built =
            build_dinov2(arch, &mut Params::from_state_dict(&sd), SIZE, &SMALL, &opts).unwrap();
        assert_eq!(
            (built.card.channels, built.card.stride),
            (Some(32), Some(14))
        );
        let out = run_tract(&built.model, &x);
        let (map, cls) = reference(&sd, prefix, arch, &x, !skip_norm);
        close(&out[0], &map, &format!("{name} patch map"));
        close(&out[1], &cls, &format!("{name} class token"));
    }
}

#[test]
fn outputs_and_sizes() {
    let arch = DinoArch::parse("dinov2-vitb14-reg").unwrap();
    let sd = random_sd(arch, "", 1);
    let build = |output, size| {
        let opts = DinoOptions {
            output,
            ..Default::default()
        };
        build_dinov2(arch, &mut Params::from_state_dict(&sd), size, &SMALL, &opts)
    };
    let m = build(DinoOutput::ClassToken, SIZE).unwrap();
    assert_eq!(
        (m.card.output, m.card.stride),
        (crate::model::OutputKind::Descriptor, None)
    );
    let mut rng = Rng::new(4);
    let x: Vec<f32> = (0..3 * SIZE.0 * SIZE.1)
        .map(|_| rng.range_f32(-1.0, 1.0))
        .collect();
    let out = run_tract(&m.model, &x);
    close(
        &out[0],
        &reference(&sd, "", arch, &x, true).1,
        "class token alone",
    );
    let e = build(DinoOutput::PatchMap, (224, 230))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("multiples of 14") && e.contains("224×230") && e.contains("224×224"),
        "{e}"
    );
    assert!(build(DinoOutput::PatchMap, (7, 14)).is_err());
}

#[test]
fn loading_refuses_missing_extra_and_mis_shaped_tensors_by_name() {
    let arch = DinoArch::parse("dinov2-vitb14").unwrap();
    let try_sd = |sd: &StateDict, prefix: Option<&str>| {
        let opts = DinoOptions {
            prefix: prefix.map(String::from),
            ..Default::default()
        };
        let mut p = Params::from_state_dict(sd);
        build_dinov2(arch, &mut p, SIZE, &SMALL, &opts)
            .map(|_| ())
            .map_err(|e| format!("{e:#}"))
    };
    let sd = random_sd(arch, "backbone.model.", 2);
    assert!(
        try_sd(&sd, None).is_ok(),
        "the prefix is found from patch_embed.proj.weight"
    );
    let mut bad = sd.clone();
    bad.remove("backbone.model.blocks.1.ls2.gamma");
    bad.insert(
        "backbone.model.blocks.0.attn.rel_pos".into(),
        Tensor::new(vec![3], vec![0.0; 3]),
    );
    bad.insert(
        "backbone.model.norm.bias".into(),
        Tensor::new(vec![31], vec![0.0; 31]),
    );
    let e = try_sd(&bad, None).unwrap_err();
    for want in [
        "missing backbone.model.blocks.1.ls2.gamma [32]",
        "mis-shaped backbone.model.norm.bias is [31], expected [32]",
        "unexpected backbone.model.blocks.0.attn.rel_pos [3]",
    ] {
        assert!(e.contains(want), "{want} not in {e}");
    }
    let e = try_sd(&sd, Some("backbone.")).unwrap_err();
    assert!(
        e.contains("no DINOv2 tensors under the prefix \"backbone.\""),
        "{e}"
    );
    // A ViT-S/14 checkpoint given for a ViT-B/14 (here 24 wide against 32): named shapes.
    let small = random_sd(arch, "", 2);
    let mut narrow = TransformerOptions {
        width: Some(24),
        heads: Some(4),
        ..SMALL
    };
    narrow.blocks = Some(2);
    let mut p = Params::from_state_dict(&small);
    let e = build_dinov2(arch, &mut p, SIZE, &narrow, &DinoOptions::default()).unwrap_err();
    let e = format!("{e:#}");
    assert!(
        e.contains("mis-shaped blocks.0.attn.proj.bias is [32], expected [24]"),
        "{e}"
    );
}

#[test]
fn parameter_counts_are_the_published_ones() {
    let n = |name: &str| {
        let a = DinoArch::parse(name).unwrap();
        dinov2_params(&a.encoder(), a.register_count(), GRID, a.swiglu())
    };
    assert_eq!(n("dinov2-vitb14"), 86_579_712);
    assert_eq!(n("dinov2-vits14"), 22_056_192);
    assert_eq!(n("dinov2-vitb14-reg") - n("dinov2-vitb14"), 4 * 768);
    assert_eq!(swiglu_hidden(4 * 1536), 4096);
    let names: Vec<&str> = zoo::ARCHITECTURES
        .into_iter()
        .filter(|n| n.starts_with("dinov2-"))
        .collect();
    assert_eq!(names.len(), 8, "{names:?}");
    for name in names {
        assert_eq!(DinoArch::parse(name).unwrap().name(), name);
        assert_eq!(name.parse::<Arch>().unwrap().name(), name);
    }
    assert!(DinoArch::parse("dinov2-vitb16").is_none());
}

#[test]
fn checkpoint_files_round_trip_under_a_prefix() {
    use crate::model::pth::checkpoint_tests::state_dict_zip;
    use ::safetensors::{serialize, tensor::TensorView, Dtype};
    let arch = DinoArch::parse("dinov2-vits14-reg").unwrap();
    let dir = std::env::temp_dir().join(format!("vgloc-dinov2-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let in_memory = |sd: &StateDict, prefix: &str| {
        let opts = DinoOptions {
            prefix: Some(prefix.into()),
            ..Default::default()
        };
        build_dinov2(arch, &mut Params::from_state_dict(sd), SIZE, &SMALL, &opts)
            .unwrap()
            .model
    };
    let from_file = |path: &std::path::Path, prefix: &str| {
        let opts = BuildOptions {
            weights: Some(path.to_path_buf()),
            size: Some(SIZE),
            transformer: SMALL,
            dinov2: DinoOptions {
                prefix: Some(prefix.into()),
                ..Default::default()
            },
            ..Default::default()
        };
        zoo::build(Arch::Dinov2(arch), &opts).unwrap()
    };
    // MegaLoc's layout: a safetensors file, `backbone.`.
    let sd = random_sd(arch, "backbone.", 5);
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = sd
        .iter()
        .map(|(k, t)| {
            (
                k.clone(),
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                t.shape.clone(),
            )
        })
        .collect();
    let views = bytes.iter().map(|(k, b, s)| {
        (
            k.as_str(),
            TensorView::new(Dtype::F32, s.clone(), b).unwrap(),
        )
    });
    let path = dir.join("model.safetensors");
    std::fs::write(&path, serialize(views, None).unwrap()).unwrap();
    let built = from_file(&path, "backbone.");
    assert_eq!(built.model, in_memory(&sd, "backbone."));
    assert!(built.card.provenance.unwrap().contains("model.safetensors"));
    // SALAD's: a Lightning .ckpt, `backbone.model.` inside `state_dict`.
    let sd = random_sd(arch, "backbone.model.", 6);
    let flat: Vec<_> = sd
        .iter()
        .map(|(k, t)| (k.clone(), t.shape.clone(), t.data.clone()))
        .collect();
    let path = dir.join("dino_salad.ckpt");
    std::fs::write(&path, state_dict_zip(&flat, "state_dict")).unwrap();
    assert_eq!(
        from_file(&path, "backbone.model.").model,
        in_memory(&sd, "backbone.model.")
    );
    // Random weights when no file is given; other architectures refuse the DINOv2 flags.
    let random = BuildOptions {
        size: Some(SIZE),
        transformer: SMALL,
        ..Default::default()
    };
    assert!(zoo::build(Arch::Dinov2(arch), &random)
        .unwrap()
        .card
        .provenance
        .unwrap()
        .contains("random"));
    let tiny = BuildOptions {
        dinov2: DinoOptions {
            skip_final_norm: true,
            ..Default::default()
        },
        ..Default::default()
    };
    assert!(zoo::build(Arch::Tiny, &tiny)
        .unwrap_err()
        .to_string()
        .contains("--no-final-norm"));
}
