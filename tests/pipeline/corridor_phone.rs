//! Phone-size photos on real data (issue 23): the corridor's queries (VPR-Bench, 160 × 120)
//! upscaled to 12 MP baseline JPEGs, as a phone would send them, then localized twice:
//! decoded at reduced scale (1/8 here, libjpeg's scaled IDCT) and decoded in full, both
//! resized by the same resizer. Recall@1 of NetVLAD-64 must agree within 0.5 (on 111
//! queries: the same count). GeM's does not, and cannot be asked to: its best right and
//! best wrong database images are within 2.5e-4 in cosine for 16 of these queries, so
//! the same full decode resized by another exact bilinear resizer (`image`'s Triangle,
//! 0.05 of 255 away) moves it by as much. GeM is held to this: every query the two paths
//! rank differently is such a near tie (|margin| < 2.5e-4), and R@1 within two queries. The per-pixel
//! difference of the network inputs is printed and bounded (BENCHMARKS.md).
//! Skips with a message when ../shared or the weights package is absent.

use crate::common;

use image::codecs::jpeg::JpegEncoder;
use image::imageops::FilterType;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use vgloc::aggregate::{AggregatorKind, AggregatorSpec, L2Mode};
use vgloc::dataset::{load_images, ImageRecord, LoadOptions, Role};
use vgloc::eval::run::{evaluate, EvalOptions, Evaluation};
use vgloc::index::Metric;
use vgloc::model::resize::resize_rgb;
use vgloc::model::ModelCard;
use vgloc::query::build::{build_database, BuildOptions};
use vgloc::query::crops::decode_target;
use vgloc::query::extract::ExtractOptions;
use vgloc::query::test_time::TestMethod;
use vgloc::query::{decode_image, decode_image_for, Pipeline, DEFAULT_MAX_PIXELS};

fn corridor() -> Option<PathBuf> {
    common::shared(
        "data/corridor/derived_gmberton_pseudo_utm/images/test",
        Path::is_dir,
        "is absent (a fresh clone has no ../shared)",
    )
}

/// Each query upscaled (Catmull-Rom) so that its longer side is 4032 pixels, written as a
/// quality-90 baseline JPEG in `dir` under its own name (the geotag is in the name).
fn phone_queries(queries: &[ImageRecord], dir: &Path) -> Vec<ImageRecord> {
    std::fs::create_dir_all(dir).unwrap();
    queries
        .par_iter()
        .map(|q| {
            let img = image::open(&q.path).unwrap().into_rgb8();
            let f = 4032.0 / img.width().max(img.height()) as f64;
            let (w, h) = (
                (img.width() as f64 * f).round() as u32,
                (img.height() as f64 * f).round() as u32,
            );
            let big = image::imageops::resize(&img, w, h, FilterType::CatmullRom);
            let path = dir.join(q.path.file_name().unwrap());
            let mut out = Vec::new();
            JpegEncoder::new_with_quality(&mut out, 90)
                .encode_image(&big)
                .unwrap();
            std::fs::write(&path, out).unwrap();
            ImageRecord {
                path,
                tag: q.tag.clone(),
            }
        })
        .collect()
}

/// A decision this close (best positive score − best negative score, cosine) is a near
/// tie: the pixel-level differences between two exact pipelines move scores by as much
/// (the two GeM queries that flip had margins of 1.3e-5 to 1.2e-4).
const NEAR_TIE: f32 = 2.5e-4;

/// Per query: right at 1, and the margin of its decision (best positive − best negative
/// score among the returned neighbours; ±∞ when all are one kind).
fn decisions(e: &Evaluation) -> Vec<(bool, f32)> {
    e.results
        .iter()
        .zip(&e.positives)
        .map(|(r, p)| {
            let best = |pos: bool| r.iter().find(|h| p.contains(&h.index) == pos);
            let right = r.first().is_some_and(|h| p.contains(&h.index));
            let margin = match (best(true), best(false)) {
                (Some(a), Some(b)) => a.score - b.score,
                (Some(_), None) => f32::INFINITY,
                _ => f32::NEG_INFINITY,
            };
            (right, margin)
        })
        .collect()
}

/// The queries decoded in full and resized by `image`'s Triangle filter (the other exact
/// bilinear resizer), saved losslessly at the network input size.
fn triangle_inputs(phone: &[ImageRecord], dir: &Path, w: u32, h: u32) -> Vec<ImageRecord> {
    std::fs::create_dir_all(dir).unwrap();
    phone
        .par_iter()
        .map(|q| {
            let full = decode_image(&std::fs::read(&q.path).unwrap(), DEFAULT_MAX_PIXELS);
            let small = image::imageops::resize(&full.unwrap(), w, h, FilterType::Triangle);
            let path = dir.join(q.path.file_name().unwrap()).with_extension("png");
            small.save(&path).unwrap();
            ImageRecord {
                path,
                tag: q.tag.clone(),
            }
        })
        .collect()
}

/// The network inputs themselves: reduced-scale decode + resize against full decode +
/// resize, over every query: the mean and largest |Δ| per sample, and the reduced size.
fn input_difference(phone: &[ImageRecord], h: usize, w: usize) -> (f64, u8, (u32, u32)) {
    let target = decode_target(TestMethod::HardResize, h, w);
    let (mut sum, mut n, mut worst, mut scaled) = (0u64, 0u64, 0u8, (0, 0));
    for q in phone {
        let bytes = std::fs::read(&q.path).unwrap();
        let small = decode_image_for(&bytes, DEFAULT_MAX_PIXELS, Some(target)).unwrap();
        scaled = small.dimensions();
        let a = resize_rgb(&small, w as u32, h as u32);
        let b = resize_rgb(
            &decode_image(&bytes, DEFAULT_MAX_PIXELS).unwrap(),
            w as u32,
            h as u32,
        );
        for (x, y) in a.as_raw().iter().zip(b.as_raw()) {
            let d = x.abs_diff(*y);
            sum += d as u64;
            n += 1;
            worst = worst.max(d);
        }
    }
    (sum as f64 / n as f64, worst, scaled)
}

#[test]
fn phone_size_queries_rank_as_with_a_full_decode() {
    let Some(root) = corridor() else { return };
    let tmp = std::env::temp_dir().join(format!("vgloc-corridor-phone-{}", std::process::id()));
    let Some(model) = common::lite0(tmp.join("model")) else {
        return;
    };
    let card = ModelCard::load_for(&model).unwrap().unwrap();
    let (h, w) = (card.preprocess.height, card.preprocess.width);
    let db_records = load_images(&root, Role::Database, &LoadOptions::default()).unwrap();
    let queries = load_images(&root, Role::Queries, &LoadOptions::default()).unwrap();
    let phone = phone_queries(&queries, &tmp.join("queries"));
    let triangle = triangle_inputs(&phone, &tmp.join("triangle"), w as u32, h as u32);
    let mut rows = Vec::new();
    for kind in [AggregatorKind::Netvlad, AggregatorKind::Gem] {
        let opts = BuildOptions {
            aggregator: AggregatorSpec {
                kind,
                l2: L2Mode::BeforePool,
                ..Default::default()
            },
            pca_dim: None,
            metric: Metric::InnerProduct,
            extract: ExtractOptions::default(),
        };
        let db = build_database(&model, card.clone(), db_records.clone(), &opts).unwrap();
        let pipeline = Pipeline::open(db.meta.pipeline.clone(), None).unwrap();
        let run = |qs: &[ImageRecord], reduced_jpeg: bool| {
            let eval = EvalOptions {
                threshold_m: 25.0,
                recall_at: vec![1, 5],
                extract: ExtractOptions {
                    reduced_jpeg,
                    ..Default::default()
                },
            };
            let e = evaluate(&db, &pipeline, qs, &eval).unwrap();
            (e.report.recall_at["1"], decisions(&e))
        };
        let (original, _) = run(&queries, true);
        let (reduced, dr) = run(&phone, true);
        let (full, df) = run(&phone, false);
        let (tri, _) = run(&triangle, false);
        let ties = df.iter().filter(|d| d.1.abs() < NEAR_TIE).count();
        let mut abs: Vec<f32> = df.iter().map(|d| d.1.abs()).collect();
        abs.sort_by(f32::total_cmp);
        let flips: Vec<(f32, f32)> = dr
            .iter()
            .zip(&df)
            .filter(|(a, b)| a.0 != b.0)
            .map(|(a, b)| (a.1, b.1))
            .collect();
        eprintln!(
            "corridor {kind:?} R@1: original {original:.1}, 12 MP reduced-scale {reduced:.1}, \
             12 MP full decode {full:.1} (resized by image's Triangle: {tri:.1}); {} queries \
             ranked differently, margins (reduced, full) {flips:?}; {ties} of {} queries are \
             near ties (|margin| < {NEAR_TIE}); |margin| p10 {:.1e}, median {:.1e}",
            flips.len(),
            df.len(),
            abs[abs.len() / 10],
            abs[abs.len() / 2]
        );
        rows.push((kind, reduced, full, flips));
    }

    let (mean, worst, scaled) = input_difference(&phone, h, w);
    eprintln!(
        "inputs {w}×{h} from {}×{} decoded against full decode + resize: mean |Δ| {mean:.2} \
         of 255, worst {worst}",
        scaled.0, scaled.1
    );
    assert!(scaled.0 < 4032 / 4, "decoded at {scaled:?}: not reduced");
    for (kind, reduced, full, flips) in rows {
        if kind == AggregatorKind::Gem {
            // Measured: 47.7 against 45.9, two queries, margins 1.3e-5 to 1.2e-4 (16 of
            // 111 queries are near ties; NetVLAD: none, median |margin| 0.066 vs GeM's 7.6e-4).
            assert!(
                flips.iter().all(|m| m.1.abs() < NEAR_TIE),
                "GeM ranks a query with a clear margin differently: {flips:?}"
            );
            assert!(flips.len() <= 2, "GeM: {} queries flipped", flips.len());
        } else {
            // NetVLAD-64 (R@1 88–89 here): the bar, 0.5 R@1, the same queries found.
            assert!(
                (reduced - full).abs() <= 0.5,
                "{kind:?} R@1 {reduced} reduced vs {full} full"
            );
        }
    }
    assert!(mean < 3.0, "mean per-sample difference {mean}");
    std::fs::remove_dir_all(&tmp).ok();
}
