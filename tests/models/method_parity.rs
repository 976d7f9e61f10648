//! Today's released models against their original code, end to end (issue 34 item 4): each
//! checkpoint in `tests/fixtures/methods/` was written by `bench/parity/methods.py` from the
//! method's own repository (its classes at small sizes, random weights, the method's own
//! file format: BoQ's and CosPlace's `.pth`, SALAD's and MixVPR's Lightning `.ckpt`,
//! MegaLoc's `.safetensors`), with the
//! original's descriptors of a fixed input at a square and a non-square size. Here
//! `vgloc models import METHOD --weights FILE` writes the backbone and the head, the backbone
//! runs on tract and on onnxruntime (which SKIPs with a message when its library is absent),
//! and the head's descriptor must equal the original's within 1e-4.

use crate::common;

use common::{s, tmp, vg};
use serde_json::Value;
use std::path::{Path, PathBuf};
use vgloc::model::runtime::{self, library, RuntimeChoice, RuntimeOptions, Threads};
use vgloc::model::{BackboneOutput, ModelCard};
use vgloc::train::file::HeadFile;

/// Largest |vgloc − original| allowed.
const TOLERANCE: f32 = 1e-4;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/methods")
}

/// The parity script's input: `x[c, h, w] = sin(0.37 c + 0.11 h + 0.07 w)`, `1×3×H×W`.
fn the_input(h: usize, w: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(3 * h * w);
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                v.push((0.37 * c as f64 + 0.11 * y as f64 + 0.07 * x as f64).sin() as f32);
            }
        }
    }
    v
}

/// Whether the onnxruntime library is there (a set but unusable VGLOC_ORT_LIB fails).
fn onnxruntime(test: &str) -> bool {
    match library::open() {
        Ok(_) => true,
        Err(library::LibraryError::NotFound { .. }) => {
            eprintln!("SKIP {test} on onnxruntime: no onnxruntime library (set VGLOC_ORT_LIB or run `vgloc runtime install onnxruntime`)");
            false
        }
        Err(e) => panic!("VGLOC_ORT_LIB is set but unusable: {e}"),
    }
}

/// The descriptor of `model` + `head` on the fixed input, on `choice`.
fn describe(model: &Path, head: &Path, choice: RuntimeChoice) -> Vec<f32> {
    let card = ModelCard::load_for(model).unwrap().unwrap();
    let (h, w) = (card.preprocess.height, card.preprocess.width);
    let opts = RuntimeOptions {
        choice,
        threads: Threads::fixed(1),
    };
    let backbone = runtime::load(model, card, &opts).unwrap();
    let x = the_input(h, w);
    let out = backbone.run(&x, 1).unwrap();
    // In a batch each image keeps its own map and token: [x, −x] against −x alone.
    let neg: Vec<f32> = x.iter().map(|v| -v).collect();
    let pair = backbone.run(&[&x[..], &neg].concat(), 2).unwrap();
    let alone = backbone.run(&neg, 1).unwrap();
    let close = |a: &BackboneOutput, b: &BackboneOutput| match (a, b) {
        (BackboneOutput::FeatureMap(a), BackboneOutput::FeatureMap(b)) => {
            // Relative to the largest value: batched kernels sum in another order.
            let d = |p: &[f32], q: &[f32]| {
                let scale = q.iter().fold(1f32, |m, v| m.max(v.abs()));
                let worst = p.iter().zip(q).fold(0f32, |m, (u, v)| m.max((u - v).abs()));
                worst <= 1e-5 * scale
            };
            d(&a.data, &b.data)
                && match (&a.token, &b.token) {
                    (Some(p), Some(q)) => d(p, q),
                    (p, q) => p.is_none() && q.is_none(),
                }
        }
        _ => false,
    };
    assert!(
        close(&pair[0], &out[0]) && close(&pair[1], &alone[0]),
        "{}: batch",
        model.display()
    );
    let BackboneOutput::FeatureMap(map) = &out[0] else {
        panic!("{}: not a feature map", model.display())
    };
    // SALAD and MegaLoc take DINOv2's class token (the model's `cls` output); BoQ does not.
    let salad = s(head).contains("salad") || s(head).contains("megaloc");
    assert_eq!(
        map.token.is_some(),
        salad,
        "{}: the class token",
        model.display()
    );
    let head = HeadFile::load(head).unwrap();
    head.aggregator.aggregate(map).unwrap()
}

/// Imports `method`'s fixture at each of its sizes and compares on both runtimes; returns
/// the largest error seen on each.
fn check(method: &str, fixture: &str) -> (f32, Option<f32>) {
    check_in(&fixtures(), method, fixture)
}

/// [`check`] on the fixture `dir/NAME.json` (its `heads`, when set, given to the import).
fn check_in(dir: &Path, method: &str, fixture: &str) -> (f32, Option<f32>) {
    let f: Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join(format!("{fixture}.json"))).unwrap(),
    )
    .unwrap();
    let weights = dir.join(f["checkpoint"].as_str().unwrap());
    let heads = f["heads"].as_u64().map(|h| h.to_string());
    let ort = onnxruntime(method);
    let (mut tract_err, mut ort_err) = (0f32, ort.then_some(0f32));
    for case in f["cases"].as_array().unwrap() {
        let size: Vec<usize> = (case["size"].as_array().unwrap().iter())
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let want: Vec<f32> = (case["descriptor"].as_array().unwrap().iter())
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        let out = tmp(&format!("{method}-{}x{}", size[0], size[1]));
        let (h, w) = (size[0].to_string(), size[1].to_string());
        let mut args = vec!["models", "import", method, "--weights", s(&weights)];
        args.extend(["--out", s(&out), "--resize", &h, &w]);
        if let Some(h) = &heads {
            args.extend(["--heads", h]);
        }
        let (ok, stdout, stderr) = vg(&args);
        assert!(ok, "{method}: {stderr}");
        let stem = stdout.split_whitespace().nth(1).unwrap();
        let model = PathBuf::from(stem);
        let head = model.with_extension("head.json");
        let mut runs = vec![(RuntimeChoice::Tract, &mut tract_err)];
        if let Some(e) = ort_err.as_mut() {
            runs.push((RuntimeChoice::Onnxruntime, e));
        }
        for (choice, worst) in runs {
            let got = describe(&model, &head, choice);
            assert_eq!(got.len(), want.len(), "{method} {size:?}: dimension");
            let err = got
                .iter()
                .zip(&want)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            eprintln!("{method} {size:?} {choice:?}: max |vgloc - original| = {err:.2e}");
            assert!(
                err < TOLERANCE,
                "{method} {size:?} on {choice:?}: max |vgloc - original| = {err}"
            );
            *worst = worst.max(err);
        }
        let _ = std::fs::remove_dir_all(&out);
    }
    (tract_err, ort_err)
}

#[test]
fn boq_dinov2_equals_the_original() {
    check("boq-dinov2", "boq_dinov2");
}

#[test]
fn boq_resnet50_equals_the_original() {
    check("boq-resnet50", "boq_resnet50");
}

#[test]
fn salad_equals_the_original() {
    check("salad", "salad");
}

#[test]
fn megaloc_equals_the_original() {
    check("megaloc", "megaloc");
}

#[test]
fn mixvpr_equals_the_original() {
    check("mixvpr", "mixvpr");
}

#[test]
fn cosplace_equals_the_original() {
    check("cosplace", "cosplace");
}

/// BoQ-DINOv2, SALAD (and MegaLoc) at their published sizes (ViT-B/14, 12 heads, 37×37
/// grid, 322×322 and 224×308), from `bench/parity/methods.py --published --out DIR` (0.7 GB,
/// 1.6 GB with MegaLoc: not committed); SKIPs unless `VGLOC_METHOD_PARITY_PUBLISHED=DIR`.
#[test]
fn published_sizes_equal_the_original() {
    let Some(dir) = std::env::var_os("VGLOC_METHOD_PARITY_PUBLISHED") else {
        eprintln!("SKIP published_sizes_equal_the_original: set VGLOC_METHOD_PARITY_PUBLISHED to the folder of `bench/parity/methods.py --published`");
        return;
    };
    let dir = Path::new(&dir);
    check_in(dir, "boq-dinov2", "boq_dinov2");
    check_in(dir, "salad", "salad");
    // MegaLoc's (1 GB) when `methods.py --published` was given --megaloc.
    if dir.join("megaloc.json").exists() {
        check_in(dir, "megaloc", "megaloc");
    }
}
