//! How an image reaches a DINOv2 input (issue 34 item 1): a size that is no multiple of 14 is
//! refused with the nearest ones unless `--fit round`, which records MegaLoc's rule in the
//! sidecar (resize to the size given, then each side to the nearest multiple of 14); the
//! preprocessing applies it to real corridor images, and `models info` and `/v1/info` report
//! it. The corridor parts SKIP with a message when `../shared` is absent.

use crate::common;

use common::http::get;
use common::server::{start, test_config_for};
use common::spec::conforms;
use common::{fails, ok, s, tmp};
use std::path::{Path, PathBuf};
use vgloc::aggregate::{AggregatorKind, AggregatorSpec};
use vgloc::dataset::{load_images, LoadOptions, Role};
use vgloc::index::Metric;
use vgloc::model::runtime::{self, RuntimeOptions};
use vgloc::model::{BackboneOutput, Fit, ModelCard};
use vgloc::query::build::{build_database, BuildOptions};
use vgloc::query::decode::decode_image;
use vgloc::query::extract::{for_each_output, ExtractOptions};

/// A one-block, 24-wide ViT-S/14 shape built by the CLI at `--resize 240 320` with `fit`.
fn build(dir: &Path, fit: &str) -> (bool, String, String) {
    common::vg(&[
        "models",
        "build",
        "dinov2-vits14",
        "--out",
        s(dir),
        "--resize",
        "240",
        "320",
        "--blocks",
        "1",
        "--width",
        "24",
        "--heads",
        "2",
        "--fit",
        fit,
    ])
}

#[test]
fn a_non_multiple_size_is_refused_or_rounded_as_megaloc_does() {
    let dir = common::fresh_dir(tmp("fit-build"));
    let (done, _, err) = build(&dir, "resize");
    assert!(!done);
    assert!(
        err.contains("got 240×320") && err.contains("238×322"),
        "{err}"
    );
    assert!(err.contains("--fit round"), "{err}");
    assert!(
        !dir.join("dinov2-vits14.onnx").exists(),
        "a refused build wrote a model"
    );
    let (done, out, err) = build(&dir, "round");
    assert!(done, "{out}{err}");
    let model = dir.join("dinov2-vits14.onnx");
    let card = ModelCard::load_for(&model).unwrap().unwrap();
    let p = &card.preprocess;
    assert_eq!((p.height, p.width), (238, 322));
    let want = Fit::RoundToMultiple {
        height: 240,
        width: 320,
        multiple: 14,
    };
    assert_eq!(p.fit, want);
    let info = ok(&["models", "info", s(&model)]);
    let line = "fit:        resize to 240×320, then to the nearest multiples of 14: 238×322";
    assert!(info.contains(line), "{info}");
    let json: serde_json::Value =
        serde_json::from_str(&ok(&["models", "info", s(&model), "--json"])).unwrap();
    assert_eq!(json["input_fit"]["kind"], "round_to_multiple");
    assert_eq!(json["output_shape"], serde_json::json!([1, 24, 17, 23]));
    // --fit is DINOv2's: another architecture refuses it by name.
    let e = fails(&[
        "models",
        "build",
        "tiny",
        "--out",
        s(&dir),
        "--fit",
        "round",
    ]);
    assert!(e.contains("--fit apply to the DINOv2 backbones"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn corridor() -> Option<PathBuf> {
    common::shared(
        "data/corridor/derived_gmberton_pseudo_utm/images/test",
        Path::is_dir,
        "is absent (a fresh clone has no ../shared)",
    )
}

fn map(o: BackboneOutput) -> (Vec<usize>, Vec<f32>) {
    match o {
        BackboneOutput::FeatureMap(m) => (vec![m.channels, m.height, m.width], m.data),
        BackboneOutput::Descriptor(d) => (vec![d.len()], d),
    }
}

#[test]
fn real_images_are_resized_twice_and_served_with_the_fit_in_info() {
    let Some(root) = corridor() else { return };
    let dir = common::fresh_dir(tmp("fit-corridor"));
    let (done, out, err) = build(&dir, "round");
    assert!(done, "{out}{err}");
    let model = dir.join("dinov2-vits14.onnx");
    let card = ModelCard::load_for(&model).unwrap().unwrap();
    let opts = RuntimeOptions::default();
    let backbone = runtime::load(&model, card.clone(), &opts).unwrap();
    let records = load_images(&root, Role::Database, &LoadOptions::default()).unwrap();
    let paths: Vec<PathBuf> = records.iter().take(3).map(|r| r.path.clone()).collect();
    let extract = ExtractOptions {
        reduced_jpeg: false,
        ..Default::default()
    };
    let mut got = vec![None; paths.len()];
    for_each_output(&*backbone, &paths, &extract, |i, o| {
        got[i] = Some(map(o));
        Ok(())
    })
    .unwrap();
    // By hand: the photo (640×480) to 240×320, then to 238×322, fed as it is.
    let resize = vgloc::model::resize::resize_rgb;
    let plain = card.preprocess.clone();
    let mut input = vec![0f32; plain.input_len()];
    for (path, got) in paths.iter().zip(got) {
        let img = decode_image(&std::fs::read(path).unwrap(), u64::MAX).unwrap();
        let (shape, values) = got.unwrap();
        assert_eq!(shape, [24, 17, 23], "{}", path.display());
        let twice = resize(&resize(&img, 320, 240), 322, 238);
        plain.write_tensor(&twice, &mut input);
        let (_, want) = map(backbone.run(&input, 1).unwrap().remove(0));
        assert_eq!(values, want, "{}", path.display());
        // Not the single resize: the fit is what made the difference.
        plain.write_tensor(&resize(&img, 322, 238), &mut input);
        let (_, once) = map(backbone.run(&input, 1).unwrap().remove(0));
        assert_ne!(values, once, "{}", path.display());
    }
    // Served: /v1/info names the fit, in the documented shape.
    let build = BuildOptions {
        aggregator: AggregatorSpec {
            kind: AggregatorKind::Gem,
            ..Default::default()
        },
        pca_dim: None,
        metric: Metric::InnerProduct,
        extract: ExtractOptions::default(),
    };
    let few = records.into_iter().take(4).collect();
    let db = build_database(&model, card, few, &build).unwrap();
    let db_path = dir.join("fit.vgdb");
    db.save(&db_path).unwrap();
    let addr = start(test_config_for(&db_path));
    let r = get(addr, "/v1/info");
    conforms("get", Some("/v1/info"), &r);
    let v = r.json();
    assert_eq!(
        (v["input_height"].as_u64(), v["input_width"].as_u64()),
        (Some(238), Some(322))
    );
    let fit = &v["input_fit"];
    assert_eq!(fit["kind"], "round_to_multiple");
    assert_eq!(
        (fit["height"].as_u64(), fit["width"].as_u64()),
        (Some(240), Some(320))
    );
    assert_eq!(fit["multiple"], 14);
}
