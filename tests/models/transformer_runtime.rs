//! Transformer backbones (issue #24) on both runtimes: small TimeSformer, ViT and CCT variants
//! run clips (`N×F×3×H×W`, whole clips only) and per-frame tokens on tract, batch-size
//! independent, and give the same numbers on onnxruntime (when its library is found).

use vgloc::model::runtime::{self, library, RuntimeChoice, RuntimeOptions, Threads};
use vgloc::model::zoo::tblocks::TransformerOptions;
use vgloc::model::zoo::{self, Arch, BuildOptions};
use vgloc::model::{Backbone, BackboneOutput, ModelCard};
use vgloc::rng::Rng;

const SMALL: TransformerOptions = TransformerOptions {
    blocks: Some(2),
    frames: None,
    width: Some(32),
    heads: Some(2),
    seqpool: false,
};

fn build(arch: &str) -> zoo::BuiltModel {
    let opts = BuildOptions {
        size: Some((32, 32)),
        seed: 1,
        transformer: SMALL,
        ..Default::default()
    };
    zoo::build(arch.parse::<Arch>().unwrap(), &opts).unwrap()
}

/// The library, or a SKIP line (a set but unusable VGLOC_ORT_LIB fails the test).
fn onnxruntime_found() -> bool {
    match library::open() {
        Ok(_) => true,
        Err(library::LibraryError::NotFound { .. }) => {
            eprintln!("SKIP the onnxruntime half: no onnxruntime library");
            false
        }
        Err(e) => panic!("VGLOC_ORT_LIB is set but unusable: {e}"),
    }
}

/// Largest absolute difference of two outputs of the same kind.
fn max_diff(a: &BackboneOutput, b: &BackboneOutput) -> f32 {
    let (a, b) = match (a, b) {
        (BackboneOutput::Descriptor(a), BackboneOutput::Descriptor(b)) => (a, b),
        (BackboneOutput::FeatureMap(a), BackboneOutput::FeatureMap(b)) => (&a.data, &b.data),
        other => panic!("{other:?}"),
    };
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

fn run_all(b: &dyn Backbone, input: &[f32], frames: usize) -> Vec<BackboneOutput> {
    b.run(input, frames).unwrap()
}

#[test]
fn tract_and_onnxruntime_run_clips_and_tokens_alike() {
    let dir = std::env::temp_dir().join(format!("vgloc-transformer-rt-{}", std::process::id()));
    let mut rng = Rng::new(9);
    let input: Vec<f32> = (0..6 * 3 * 32 * 32).map(|_| rng.normal()).collect();
    let ort = onnxruntime_found();
    for arch in ["timesformer-b16", "vit-b16", "cct-14-7x2"] {
        let path = build(arch).save(&dir).unwrap();
        let card = ModelCard::load_for(&path).unwrap().unwrap();
        let load = |choice| {
            let o = RuntimeOptions {
                choice,
                threads: Threads::fixed(1),
            };
            runtime::load(&path, card.clone(), &o).unwrap()
        };
        let tract = load(RuntimeChoice::Tract);
        // Six frames: two clips of 3 for TimeSformer, six frames' tokens for the others.
        let outs = run_all(tract.as_ref(), &input, 6);
        let values: Vec<f32> = match arch {
            "timesformer-b16" => {
                assert_eq!(outs.len(), 2);
                let e = tract.run(&input[..3 * 32 * 32], 1).unwrap_err().to_string();
                assert!(e.contains("exactly 3 frames") && e.contains("got 1"), "{e}");
                outs.iter()
                    .flat_map(|o| match o {
                        BackboneOutput::Descriptor(d) => {
                            assert_eq!(d.len(), 32);
                            d.clone()
                        }
                        other => panic!("{other:?}"),
                    })
                    .collect()
            }
            _ => {
                assert_eq!(outs.len(), 6);
                outs.iter()
                    .flat_map(|o| match o {
                        BackboneOutput::FeatureMap(m) => {
                            assert_eq!((m.channels, m.height, m.width), (32, 1, 4), "{arch}");
                            m.data.clone()
                        }
                        other => panic!("{other:?}"),
                    })
                    .collect()
            }
        };
        assert!(values.iter().all(|v| v.is_finite()) && values.iter().any(|v| *v != 0.0));
        // The clips of a batch are independent: the second clip alone gives the same.
        let second = run_all(tract.as_ref(), &input[3 * 3 * 32 * 32..], 3);
        assert_eq!(second.len(), if arch == "timesformer-b16" { 1 } else { 3 });
        let worst = max_diff(&second[second.len() - 1], &outs[outs.len() - 1]);
        assert!(
            worst < 1e-4,
            "{arch}: batch of 2 vs 1 clip differ by {worst}"
        );
        if ort {
            let o = run_all(load(RuntimeChoice::Onnxruntime).as_ref(), &input, 6);
            assert_eq!(o.len(), outs.len());
            for (a, b) in o.iter().zip(&outs) {
                let worst = max_diff(a, b);
                assert!(
                    worst < 1e-3,
                    "{arch}: tract and onnxruntime differ by {worst}"
                );
            }
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The input of `tests/fixtures/transformers/make_transformer_fixtures.py`: `n` frames 3×32×32.
fn fixture_frames(n: usize) -> Vec<f32> {
    (0..n * 3 * 32 * 32)
        .map(|i| ((i as u64 * 7919) % 1000) as f32 / 500.0 - 1.0)
        .collect()
}

/// Every output as rows of D values: descriptors, or a map's tokens in order.
fn rows(outs: &[BackboneOutput]) -> Vec<f32> {
    outs.iter()
        .flat_map(|o| match o {
            BackboneOutput::Descriptor(d) => d.clone(),
            BackboneOutput::FeatureMap(m) => (0..m.locations()).flat_map(|t| m.local(t)).collect(),
        })
        .collect()
}

#[test]
fn pytorch_checkpoints_give_pytorchs_outputs() {
    let fixtures =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/transformers");
    let expected: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixtures.join("expected.json")).unwrap())
            .unwrap();
    let dir = std::env::temp_dir().join(format!("vgloc-transformer-pt-{}", std::process::id()));
    let input = fixture_frames(6);
    // (arch, key in expected.json, options): TimeSformer's 8-frame time embedding is
    // resized to the model's 3 frames, as the original does.
    let cases = [
        ("vit-b16", "vit-b16", SMALL),
        (
            "timesformer-b16",
            "timesformer-b16",
            TransformerOptions {
                frames: Some(3),
                ..SMALL
            },
        ),
        ("cct-14-7x2", "cct-14-7x2", SMALL),
        (
            "cct-14-7x2",
            "cct-14-7x2-seqpool",
            TransformerOptions {
                seqpool: true,
                ..SMALL
            },
        ),
    ];
    for (arch, key, t) in cases {
        let weights = fixtures.join(format!("{arch}.pth"));
        let opts = BuildOptions {
            weights: Some(weights.clone()),
            size: Some((32, 32)),
            transformer: t,
            ..Default::default()
        };
        let built = zoo::build(arch.parse::<Arch>().unwrap(), &opts).unwrap();
        let provenance = built.card.provenance.clone().unwrap();
        assert!(provenance.starts_with("PyTorch checkpoint"), "{provenance}");
        let path = built.save(&dir.join(key)).unwrap();
        let card = ModelCard::load_for(&path).unwrap().unwrap();
        let o = RuntimeOptions {
            choice: RuntimeChoice::Tract,
            threads: Threads::fixed(1),
        };
        let b = runtime::load(&path, card, &o).unwrap();
        let got = rows(&b.run(&input, 6).unwrap());
        let want: Vec<f32> = expected[key]["data"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(got.len(), want.len(), "{key}");
        let worst = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        let scale = want.iter().map(|v| v.abs()).fold(0f32, f32::max);
        assert!(
            worst <= 1e-4 * scale.max(1.0),
            "{key}: off PyTorch by {worst} (values up to {scale})"
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
