//! ResNet-50 against torchvision's (`bench/parity/resnet50.py`): a narrow ResNet-50 of
//! torchvision's names (widths / 32, `tests/fixtures/zoo/resnet50_w32.pth`) saved under each
//! method's names, cut after `layer3` (MixVPR, BoQ) and after `layer4` (CosPlace,
//! EigenPlaces), run in tract on a fixed 48×80 input and compared with torch's outputs; the
//! full-size ResNet-50 when `VGLOC_RESNET50_PARITY` names the script's `full` folder.

use crate::model::pth::checkpoint_tests::state_dict_zip;
use crate::model::pth::{load_checkpoint, StateDict};
use crate::model::zoo::{self, Arch, BuildOptions};
use std::path::{Path, PathBuf};
use tract_onnx::pb::ModelProto;
use tract_onnx::prelude::*;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/zoo")
        .join(name)
}

/// The script's input: `sin(0.37 c + 0.11 h + 0.07 w)`, `1×3×h×w`.
fn the_input(h: usize, w: usize) -> Vec<f32> {
    let mut x = Vec::with_capacity(3 * h * w);
    for c in 0..3 {
        for y in 0..h {
            for i in 0..w {
                x.push((0.37 * c as f64 + 0.11 * y as f64 + 0.07 * i as f64).sin() as f32);
            }
        }
    }
    x
}

fn run_tract(model: &ModelProto, (h, w): (usize, usize)) -> Vec<f32> {
    let plan = tract_onnx::onnx()
        .model_for_proto_model(model)
        .and_then(|m| m.with_input_fact(0, f32::fact([1, 3, h, w]).into()))
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .expect("tract loads the model");
    let input = tract_onnx::prelude::Tensor::from_shape(&[1, 3, h, w], &the_input(h, w)).unwrap();
    let out = plan.run(tvec!(input.into())).expect("tract runs it");
    out[0]
        .to_plain_array_view::<f32>()
        .unwrap()
        .iter()
        .copied()
        .collect()
}

/// Builds ResNet-50 cut after layer3 or layer4 from the checkpoint file `weights`.
fn build(weights: &Path, conv5: bool, size: (usize, usize)) -> anyhow::Result<zoo::BuiltModel> {
    let opts = BuildOptions {
        weights: Some(weights.to_path_buf()),
        size: Some(size),
        ..Default::default()
    };
    zoo::build(Arch::ResNet { depth: 50, conv5 }, &opts)
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()))
}

/// `sd` renamed as `method` saves its model, as a file: `(name, wrapper)`.
fn as_method(sd: &StateDict, method: &str, conv5: bool) -> Vec<u8> {
    let children = [
        "conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4",
    ];
    let index = |k: &str| {
        let (head, tail) = k.split_once('.').unwrap();
        let i = children.iter().position(|c| *c == head).unwrap();
        format!("{i}.{tail}")
    };
    let keep = |k: &str| conv5 || !k.starts_with("layer4.");
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = sd
        .iter()
        .filter(|(k, t)| keep(k) && t.is_float() && !k.ends_with("num_batches_tracked"))
        .map(|(k, t)| {
            let name = match method {
                "torchvision" => k.clone(),
                "mixvpr" => format!("backbone.model.{k}"),
                "boq" => format!("backbone.net.{}", index(k)),
                _ => format!("backbone.{}", index(k)), // cosplace, eigenplaces
            };
            (name, t.shape.clone(), t.data.clone())
        })
        .collect();
    // The head beside the backbone, which the backbone's build leaves alone.
    let head = match method {
        "mixvpr" => "aggregator.channel_proj.weight",
        "boq" => "aggregator.proj_c.weight",
        _ => "aggregation.3.weight",
    };
    tensors.push((head.into(), vec![2, 3], vec![0.5; 6]));
    // MixVPR's file is a Lightning checkpoint: the weights under `state_dict`.
    state_dict_zip(&tensors, if method == "mixvpr" { "state_dict" } else { "" })
}

#[test]
fn resnet_parity_with_torchvision_under_each_methods_names() {
    let text = std::fs::read_to_string(fixture("resnet50_w32.json")).unwrap();
    let want: serde_json::Value = serde_json::from_str(&text).unwrap();
    let side = |i: usize| want["input"][i].as_u64().unwrap() as usize;
    let size = (side(0), side(1));
    let sd = load_checkpoint(&fixture("resnet50_w32.pth")).unwrap();
    let dir = std::env::temp_dir().join(format!("vgloc-resnet-parity-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let cases = [
        ("torchvision", false),
        ("torchvision", true),
        ("mixvpr", false),
        ("boq", false),
        ("cosplace", true),
    ];
    for (method, conv5) in cases {
        let cut = if conv5 { "conv5" } else { "conv4" };
        let path = dir.join(format!("{method}-{cut}.pth"));
        std::fs::write(&path, as_method(&sd, method, conv5)).unwrap();
        let built = build(&path, conv5, size).unwrap();
        let shape: Vec<usize> = serde_json::from_value(want[cut]["shape"].clone()).unwrap();
        assert_eq!(built.card.channels, Some(shape[0]), "{method} {cut}");
        let expect: Vec<f32> = serde_json::from_value(want[cut]["values"].clone()).unwrap();
        let got = run_tract(&built.model, size);
        let d = max_diff(&got, &expect);
        eprintln!("{method} {cut}: max |tract − torch| = {d:.2e}");
        assert!(d <= 1e-4, "{method} {cut}: {d}");
    }
    // MixVPR's checkpoint has no layer4: the full network is refused naming the tensor.
    let e = format!(
        "{:#}",
        build(&dir.join("mixvpr-conv4.pth"), true, size).unwrap_err()
    );
    assert!(
        e.contains("layer4.0.downsample.0.weight") && e.contains("[64, 32, 1, 1]"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn resnet_parity_full_size_when_the_scripts_folder_is_given() {
    let Some(dir) = std::env::var_os("VGLOC_RESNET50_PARITY").map(PathBuf::from) else {
        eprintln!(
            "SKIP: VGLOC_RESNET50_PARITY is not set (python bench/parity/resnet50.py full DIR)"
        );
        return;
    };
    let size = (224, 320);
    for (cut, conv5) in [("conv4", false), ("conv5", true)] {
        let bytes = std::fs::read(dir.join(format!("{cut}.f32"))).unwrap();
        let want: Vec<f32> = bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        let built = build(&dir.join("resnet50.pth"), conv5, size).unwrap();
        let got = run_tract(&built.model, size);
        let d = max_diff(&got, &want);
        let scale = want.iter().fold(0f32, |m, x| m.max(x.abs()));
        eprintln!(
            "ResNet-50 {cut} at 224×320: max |tract − torch| = {d:.2e} (max |out| {scale:.1})"
        );
        assert!(d <= 1e-4, "{cut}: {d}");
    }
}
