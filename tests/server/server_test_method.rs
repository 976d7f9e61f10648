//! `POST /localize?test_method=M`: the test-time methods of `vgloc eval --test-method`,
//! through real HTTP on 127.0.0.1 with the tiny model and a small synthetic city. The
//! ranking must be the evaluation library's for the same image, and the backbones compiled
//! for other input sizes must be cached (and the cache bounded).

use crate::common;

use common::{http::*, server::*, spec::conforms};
use std::path::Path;
use vgloc::index::SearchParams;
use vgloc::query::describe::describe_and_search;
use vgloc::query::extract::ExtractOptions;
use vgloc::query::test_time::{TestMethod, TestTimeOptions};
use vgloc::query::Pipeline;

/// A query of another aspect ratio than the database's 96 × 128 (so that `single_query`,
/// `central_crop` and the crops do not reduce to a plain resize), written as PNG.
fn odd_query(dir: &Path, i: usize, width: u32, height: u32) -> std::path::PathBuf {
    let f = fixture();
    let img = vgloc::query::open_image(&f.queries[i], u64::MAX).unwrap();
    let img = image::imageops::resize(&img, width, height, image::imageops::FilterType::Triangle);
    let path = dir.join(format!("odd-{i}-{width}x{height}.png"));
    std::fs::write(&path, png(&img)).unwrap();
    path
}

#[test]
fn every_test_method_answers_with_k_candidates() {
    let f = fixture();
    let addr = main_server();
    let body = read(&f.queries[1]);
    for m in TestMethod::ALL {
        let v = localize_ok(addr, &format!("?test_method={m}&k=4"), "image/jpeg", &body);
        assert_eq!(v["test_method"], m.name());
        let c = v["candidates"].as_array().unwrap();
        assert_eq!(c.len(), 4, "{m}: {v}");
        assert_eq!(v["estimate"]["utm_east"], c[0]["utm_east"]);
    }
    // The default is hard_resize, and the eval spellings are accepted.
    let v = localize_ok(addr, "?k=2", "image/jpeg", &body);
    assert_eq!(v["test_method"], "hard_resize");
    let v = localize_ok(
        addr,
        "?test_method=maj_voting&majority_weight=0.5",
        "image/jpeg",
        &body,
    );
    assert_eq!(v["test_method"], "majority_voting");
    // A database image still comes back first through the crops.
    let v = localize_ok(
        addr,
        "?test_method=nearest_crop",
        "image/jpeg",
        &read(&f.db_images[6]),
    );
    assert_eq!(v["candidates"][0]["id"], 6);
}

#[test]
fn bad_test_method_parameters_are_400() {
    let f = fixture();
    let addr = main_server();
    let body = read(&f.queries[0]);
    for (q, code, needles) in [
        (
            "?test_method=ten_crops",
            "invalid_parameter",
            TestMethod::ALL.map(TestMethod::name).to_vec(),
        ),
        ("?majority_weight=abc", "invalid_parameter", vec!["≥ 0"]),
        // The maximum openapi.yaml declares (accepted before, up to f32's range).
        (
            "?test_method=majority_voting&majority_weight=1000.5",
            "invalid_parameter",
            vec!["≤ 1000"],
        ),
        (
            "?test_method=majority_voting&majority_weight=-1",
            "invalid_parameter",
            vec!["≥ 0"],
        ),
        (
            "?test_method=five_crops&test_method=five_crops",
            "invalid_parameter",
            vec!["more than once"],
        ),
        (
            "?test-method=five_crops",
            "unknown_parameter",
            vec!["test_method"],
        ),
    ] {
        let r = post(addr, &format!("/localize{q}"), Some("image/jpeg"), &body);
        assert_eq!(
            (r.status, r.code().as_str()),
            (400, code),
            "{q}: {}",
            r.text()
        );
        conforms("post", Some("/localize"), &r);
        let msg = r.json()["error"]["message"].as_str().unwrap().to_string();
        for n in needles {
            assert!(msg.contains(n), "{q}: {msg}");
        }
    }
}

/// Every parameter at its documented default is a valid request (schemathesis' first
/// example): `majority_weight` beside another method is checked and has no effect, as
/// `nprobe` has none on a Flat index. It was a 400 before.
#[test]
fn every_parameter_at_its_default_answers_as_no_parameter_does() {
    let f = fixture();
    let addr = main_server();
    let body = read(&f.queries[0]);
    let plain = localize_ok(addr, "", "image/jpeg", &body);
    let defaults = localize_ok(
        addr,
        "?k=10&test_method=hard_resize&majority_weight=0.01&nprobe=16&ef_search=64",
        "image/jpeg",
        &body,
    );
    assert_eq!(ids(&defaults), ids(&plain));
    assert_eq!(defaults["test_method"], "hard_resize");
    let other = localize_ok(
        addr,
        "?test_method=five_crops&majority_weight=3",
        "image/jpeg",
        &body,
    );
    let five = localize_ok(addr, "?test_method=five_crops", "image/jpeg", &body);
    assert_eq!(ids(&other), ids(&five));
}

/// The ranking and scores of the server equal those of `vgloc eval`'s library call
/// ([`describe_and_search`]) for the same image, for every method.
#[test]
fn crop_methods_give_the_eval_ranking() {
    let f = fixture();
    let addr = main_server();
    let dir = f.dir.join("odd-queries");
    std::fs::create_dir_all(&dir).unwrap();
    let pipeline = Pipeline::open(f.db.meta.pipeline.clone(), None).unwrap();
    let k = 6;
    let queries = [odd_query(&dir, 2, 150, 90), odd_query(&dir, 3, 80, 120)];
    let mut rankings = std::collections::BTreeSet::new();
    for m in TestMethod::ALL {
        let tt = TestTimeOptions {
            method: m,
            ..Default::default()
        };
        let run = describe_and_search(
            &f.db,
            &pipeline,
            &queries,
            k,
            &SearchParams::default(),
            &ExtractOptions::default(),
            &tt,
        )
        .unwrap();
        for (q, want) in queries.iter().zip(&run.results) {
            let v = localize_ok(
                addr,
                &format!("?test_method={m}&k={k}"),
                "image/png",
                &read(q),
            );
            let got = v["candidates"].as_array().unwrap();
            let ids: Vec<u64> = got.iter().map(|c| c["id"].as_u64().unwrap()).collect();
            let want_ids: Vec<u64> = want.iter().map(|n| n.index as u64).collect();
            assert_eq!(ids, want_ids, "{m} {}", q.display());
            rankings.insert((q.clone(), ids));
            for (c, n) in got.iter().zip(want) {
                let s = c["score"].as_f64().unwrap();
                assert!((s - n.score as f64).abs() < 1e-4, "{m}: {s} vs {}", n.score);
            }
        }
    }
    // The methods do differ on these queries, so the comparison tells them apart.
    assert!(
        rankings.len() > queries.len(),
        "every method ranked alike: {rankings:?}"
    );
}

/// Repeated requests at a size reuse its compiled backbone; `single_query` at many aspect
/// ratios keeps at most 8 compiled.
#[test]
fn sized_backbones_are_cached_and_bounded() {
    let f = fixture();
    let addr = start(test_config());
    let dir = f.dir.join("cache-queries");
    std::fs::create_dir_all(&dir).unwrap();
    let compiled = || metric(addr, "vgloc_sized_pipeline_compilations").unwrap();
    let held = || metric(addr, "vgloc_sized_pipelines").unwrap();
    let q = read(&f.queries[4]);
    localize_ok(addr, "?test_method=five_crops", "image/jpeg", &q);
    assert_eq!((compiled(), held()), (1.0, 1.0), "one 96 × 96 backbone");
    for m in ["five_crops", "nearest_crop", "majority_voting"] {
        localize_ok(addr, &format!("?test_method={m}"), "image/jpeg", &q);
    }
    assert_eq!(
        compiled(),
        1.0,
        "the crops share the cached 96 × 96 backbone"
    );
    // Eleven aspect ratios: each one shape under single_query (shorter side 96).
    let shapes: Vec<std::path::PathBuf> = (0..11)
        .map(|i| odd_query(&dir, 5, 100 + 14 * i, 80))
        .collect();
    for p in &shapes {
        localize_ok(addr, "?test_method=single_query&k=3", "image/png", &read(p));
    }
    assert_eq!(compiled(), 12.0);
    assert_eq!(held(), 8.0, "the cache is bounded");
    // The most recent shape is still cached.
    localize_ok(
        addr,
        "?test_method=single_query&k=3",
        "image/png",
        &read(&shapes[10]),
    );
    assert_eq!(compiled(), 12.0);
}

/// A very elongated image is refused by the test-time methods (its scaled input would be
/// huge) and still answered by hard_resize.
#[test]
fn elongated_images_are_refused_by_the_crop_methods() {
    let f = fixture();
    let addr = main_server();
    let dir = f.dir.join("elongated");
    std::fs::create_dir_all(&dir).unwrap();
    let body = read(&odd_query(&dir, 0, 2000, 20));
    for m in ["single_query", "central_crop", "five_crops"] {
        let r = post(
            addr,
            &format!("/localize?test_method={m}"),
            Some("image/png"),
            &body,
        );
        assert_eq!(
            (r.status, r.code().as_str()),
            (400, "aspect_ratio_too_large"),
            "{m}"
        );
        assert!(r.text().contains("hard_resize"), "{}", r.text());
        conforms("post", Some("/localize"), &r);
    }
    localize_ok(addr, "?k=2", "image/png", &body);
}
