//! Extraction over image files: whatever the batch size, every image comes out once, in
//! order, with the features a single-image run gives (decoding groups and backbone
//! batches are independent, so their edges must line up).

use crate::common;

use common::{build_tiny, synth, tmp};
use vgloc::dataset::{load_images, LoadOptions, Role};
use vgloc::model::runtime::tract::TractBackbone;
use vgloc::model::{BackboneOutput, ModelCard};
use vgloc::query::extract::{for_each_output, warm_up, ExtractOptions, DECODE_GROUP};

fn features(out: BackboneOutput) -> Vec<f32> {
    match out {
        BackboneOutput::FeatureMap(m) => m.data,
        BackboneOutput::Descriptor(d) => d,
    }
}

#[test]
fn every_batch_size_gives_the_single_image_features_in_order() {
    let dir = tmp("extract");
    synth(&dir.join("city"), "10", ["48", "64"], "2");
    build_tiny(&dir.join("models"));
    let model = dir.join("models/tiny.onnx");
    let mut card = ModelCard::load_for(&model).unwrap().unwrap();
    (card.preprocess.height, card.preprocess.width) = (48, 64);
    let backbone = TractBackbone::load(&model, card).unwrap();
    let records = load_images(&dir.join("city"), Role::Database, &LoadOptions::default()).unwrap();
    let paths: Vec<_> = records.iter().map(|r| r.path.clone()).collect();
    // More images than a decoding group and not a multiple of the batches below.
    assert!(
        paths.len() > DECODE_GROUP && paths.len() % 3 != 0,
        "{}",
        paths.len()
    );
    let run = |batch: usize| {
        let opts = ExtractOptions {
            batch_size: batch,
            ..Default::default()
        };
        warm_up(&backbone, paths.len(), &opts).unwrap();
        let mut got: Vec<(usize, Vec<f32>)> = Vec::new();
        for_each_output(&backbone, &paths, &opts, |i, out| {
            got.push((i, features(out)));
            Ok(())
        })
        .unwrap();
        got
    };
    let single = run(1);
    let order: Vec<usize> = single.iter().map(|(i, _)| *i).collect();
    assert_eq!(order, (0..paths.len()).collect::<Vec<_>>());
    for batch in [3, DECODE_GROUP, DECODE_GROUP + 5, paths.len() + 1] {
        let got = run(batch);
        assert_eq!(got.len(), single.len(), "batch {batch}");
        for ((i, a), (j, b)) in got.iter().zip(&single) {
            assert_eq!(i, j, "batch {batch}");
            let diff = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(diff < 1e-4, "batch {batch}, image {i}: {diff}");
        }
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
