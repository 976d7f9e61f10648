//! Real data: the corridor dataset (VPR-Bench, 111 + 111 real images) in `../shared`, with
//! the ImageNet EfficientNet-Lite0 imported from its PyPI weights package. Reference Recall@1
//! values come from a PyTorch + FAISS run of the same model on the same images (issue #2).
//! Skips with a message when the data or the weights package cannot be had.

use crate::common;

use std::path::{Path, PathBuf};
use vgloc::aggregate::{AggregatorKind, AggregatorSpec, L2Mode};
use vgloc::dataset::{load_images, LoadOptions, Role};
use vgloc::eval::run::{evaluate, EvalOptions};
use vgloc::index::Metric;
use vgloc::model::ModelCard;
use vgloc::query::build::{build_database, BuildOptions};
use vgloc::query::extract::ExtractOptions;
use vgloc::query::Pipeline;

fn corridor() -> Option<PathBuf> {
    common::shared(
        "data/corridor/derived_gmberton_pseudo_utm/images/test",
        Path::is_dir,
        "is absent (a fresh clone has no ../shared)",
    )
}

fn model() -> Option<PathBuf> {
    common::lite0(std::env::temp_dir().join(format!("vgloc-corridor-{}", std::process::id())))
}

/// Recall@1 of `spec` on the corridor.
fn recall1(root: &Path, model: &Path, spec: AggregatorSpec) -> f64 {
    let card = ModelCard::load_for(model).unwrap().unwrap();
    let db_records = load_images(root, Role::Database, &LoadOptions::default()).unwrap();
    let queries = load_images(root, Role::Queries, &LoadOptions::default()).unwrap();
    let extract = ExtractOptions::default();
    let opts = BuildOptions {
        aggregator: spec,
        pca_dim: None,
        metric: Metric::InnerProduct,
        extract: extract.clone(),
    };
    let db = build_database(model, card, db_records, &opts).unwrap();
    let pipeline = Pipeline::open(db.meta.pipeline.clone(), None).unwrap();
    let eval = EvalOptions {
        threshold_m: 25.0,
        recall_at: vec![1, 5],
        extract,
    };
    evaluate(&db, &pipeline, &queries, &eval)
        .unwrap()
        .report
        .recall_at["1"]
}

#[test]
fn efficientnet_lite0_reproduces_the_reference_recalls() {
    let (Some(root), Some(model)) = (corridor(), model()) else {
        return;
    };
    let spec = |kind, l2, seed| AggregatorSpec {
        kind,
        l2,
        seed,
        ..Default::default()
    };
    // GeM p=3, l2 before_pool: reference 58.6 ± 1.
    let gem = recall1(
        &root,
        &model,
        spec(AggregatorKind::Gem, L2Mode::BeforePool, 0),
    );
    assert!((gem - 58.6).abs() <= 1.0, "GeM R@1 {gem}");
    // SPoC without local L2: reference 61.3.
    let spoc = recall1(&root, &model, spec(AggregatorKind::Spoc, L2Mode::None, 0));
    assert!((spoc - 61.3).abs() <= 1.0, "SPoC R@1 {spoc}");
    // NetVLAD-64 with the benchmark's initial assignment α·ĉ: the reference spread over
    // k-means seeds 0–3 is 84.7–89.2; one query is 0.9 points. Ours: 88.3, 88.3, 84.7, 87.4
    // (mean 87.2).
    let nv: Vec<f64> = (0..4)
        .map(|s| {
            recall1(
                &root,
                &model,
                spec(AggregatorKind::Netvlad, L2Mode::BeforePool, s),
            )
        })
        .collect();
    let mean = nv.iter().sum::<f64>() / nv.len() as f64;
    // The earlier 2α·ĉ (--netvlad-alpha-scale 2): reference 88.3–91.0; ours 90.1 at seed 0.
    let two_alpha = recall1(
        &root,
        &model,
        AggregatorSpec {
            assignment_scale: 2.0,
            ..spec(AggregatorKind::Netvlad, L2Mode::BeforePool, 0)
        },
    );
    eprintln!("GeM {gem:.1}, SPoC(none) {spoc:.1}, NetVLAD seeds {nv:?} (mean {mean:.1}), 2α {two_alpha:.1}");
    assert!(
        nv.iter().all(|r| (83.5..=90.5).contains(r)) && (85.5..=89.0).contains(&mean),
        "NetVLAD R@1 {nv:?}"
    );
    assert!(
        (87.4..=91.9).contains(&two_alpha),
        "2α NetVLAD R@1 {two_alpha}"
    );
    // Aggregation matters: NetVLAD clearly beats GeM here.
    assert!(mean > gem + 20.0);
}
