//! Clip backbones (issue #24) on both runtimes: small TimeSformer, ViT and CCT variants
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
    let dir = std::env::temp_dir().join(format!("vgloc-clip-rt-{}", std::process::id()));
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
