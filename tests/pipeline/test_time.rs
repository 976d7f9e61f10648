//! `vgloc eval --test-method M` for every method on a small synthetic city with the tiny
//! random model: each run succeeds and its JSON carries the test method, the localisation
//! errors and the cost report.

use crate::common;

use common::{build_tiny, fails, ok, s, synth, tmp};

#[test]
fn every_test_method_evaluates_and_reports_costs() {
    let dir = tmp("methods");
    let city = dir.join("city");
    synth(&city, "20", ["96", "128"], "3");
    let models = dir.join("models");
    build_tiny(&models);
    let db = dir.join("gem.vgdb");
    // The database input (64×96) differs from the images (96×128), so single_query (64×85)
    // and the square crops (64×64) run the backbone at other shapes than the database.
    ok(&[
        "index",
        "--model",
        s(&models.join("tiny.onnx")),
        "--aggregator",
        "gem",
        "--database",
        s(&city),
        "--out",
        s(&db),
        "--resize",
        "64",
        "96",
    ]);
    let methods = [
        ("hard_resize", 1.0, [64, 96]),
        ("single_query", 1.0, [64, 85]),
        ("central_crop", 1.0, [64, 96]),
        ("five_crops", 5.0, [64, 64]),
        ("nearest_crop", 5.0, [64, 64]),
        ("majority_voting", 5.0, [64, 64]),
    ];
    let mut base_flops = 0.0;
    for (method, runs, shape) in methods {
        let json = dir.join(format!("{method}.json"));
        let table = ok(&[
            "eval",
            "--db",
            s(&db),
            "--queries",
            s(&city),
            "--recall",
            "1,3,7",
            "--test-method",
            method,
            "--majority-weight",
            "0.05",
            "--json",
            s(&json),
        ]);
        assert!(table.contains(&format!("test method {method}")), "{table}");
        assert!(table.contains("localisation error"), "{table}");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(v["test_method"], method);
        assert_eq!(
            v["majority_weight"].is_number(),
            method == "majority_voting",
            "{v}"
        );
        for n in ["1", "3", "7"] {
            let r = v["recall_at"][n].as_f64().unwrap();
            assert!((0.0..=100.0).contains(&r), "{v}");
        }
        let loc = &v["localization"];
        assert!(loc["top1_median_m"].as_f64().unwrap() >= 0.0, "{v}");
        assert!(loc["weighted_p90_m"].as_f64().unwrap() >= 0.0, "{v}");
        let cost = &v["cost"];
        assert_eq!(cost["input_size"], serde_json::json!([64, 96]));
        assert_eq!(cost["backbone_runs_per_query"].as_f64(), Some(runs), "{v}");
        assert!(cost["params"].as_u64().unwrap() > 0, "{v}");
        assert!(cost["model_size_mb"].as_f64().unwrap() > 0.0, "{v}");
        // Table 4.4's N × d × 4.
        let (n, d) = (
            v["num_database"].as_u64().unwrap(),
            v["descriptor_dim"].as_u64().unwrap(),
        );
        assert_eq!(cost["db_memory_estimate_bytes"].as_u64(), Some(n * d * 4));
        let flops = cost["backbone_flops"].as_f64().unwrap();
        let per_query = cost["query_flops_per_image"].as_f64().unwrap();
        if method == "hard_resize" {
            base_flops = flops;
            assert_eq!(per_query, flops);
        }
        // A convolutional backbone's FLOPs scale with the pixels it sees (±5% for borders).
        let expect = base_flops * runs * (shape[0] * shape[1]) as f64 / (64.0 * 96.0);
        assert!(
            (per_query / expect - 1.0).abs() < 0.05,
            "{method}: {per_query} vs {expect}"
        );
    }
}

#[test]
fn unknown_test_methods_and_bad_weights_are_refused() {
    let err = fails(&[
        "eval",
        "--db",
        "x.vgdb",
        "--queries",
        "q",
        "--test-method",
        "ten_crops",
    ]);
    assert!(err.contains("majority_voting"), "{err}");
    let err = fails(&[
        "eval",
        "--db",
        "x.vgdb",
        "--queries",
        "q",
        "--majority-weight=-1",
    ]);
    assert!(err.contains("--majority-weight"), "{err}");
}

#[test]
fn bench_run_writes_the_tables_and_resumes() {
    let dir = tmp("bench");
    let city = dir.join("city");
    synth(&city, "12", ["64", "96"], "4");
    let models = dir.join("models");
    build_tiny(&models);
    // Paths relative to the grid file.
    let grid = dir.join("grid.toml");
    std::fs::write(
        &grid,
        "models = [{ path = \"models/tiny.onnx\", resize = [64, 96] }]\n\
         datasets = [{ name = \"city\", root = \"city/images/test\" }]\n\
         aggregators = [\"gem\"]\n\
         pca_dims = [0, 16, 5000]\n\
         index_specs = [\"Flat\", \"IVF2,Flat\", \"PQ4\"]\n\
         test_methods = [\"hard_resize\", \"majority_voting\"]\n\
         recall = [1, 3]\n",
    )
    .unwrap();
    let out = dir.join("out");
    ok(&["bench", "run", "--grid", s(&grid), "--out", s(&out)]);
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 8);
    assert!(rows.iter().any(|r| r["test_method"] == "majority_voting"
        && r["pca_dim"] == 16
        && r["index_spec"] == "IVF2,Flat"));
    assert!(rows
        .iter()
        .all(|r| !r["git_commit"].as_str().unwrap().is_empty()));
    let csv = std::fs::read_to_string(out.join("results.csv")).unwrap();
    assert_eq!(csv.lines().count(), 9);
    assert!(csv.lines().next().unwrap().contains("R@1,R@3"), "{csv}");
    let md = std::fs::read_to_string(out.join("results.md")).unwrap();
    assert!(md.contains("| majority_voting |"), "{md}");
    // PQ cannot train on 12 images and PCA 5000 exceeds them: skipped with the reason,
    // the other rows still run.
    let skipped: Vec<&str> = md.lines().filter(|l| l.starts_with("* `city|")).collect();
    assert_eq!(skipped.len(), 10, "{md}");
    assert!(
        skipped
            .iter()
            .any(|l| l.contains("|PQ4|") && l.contains("256")),
        "{md}"
    );
    assert!(
        skipped
            .iter()
            .any(|l| l.contains("pca5000") && l.contains("PCA")),
        "{md}"
    );
    // The figures: R@N curves of Flat without PCA (one line per method), recall vs time of
    // hard_resize (one marker per row), recall vs dimension (full and PCA 16).
    let svg = |name: &str| {
        assert!(md.contains(&format!("]({name})")), "{md}");
        std::fs::read_to_string(out.join(name)).unwrap()
    };
    let curves = svg("recall-at-n.svg");
    assert_eq!(curves.matches("<polyline").count(), 2, "{curves}");
    let times = svg("recall-vs-time.svg");
    assert_eq!(times.matches("<circle").count(), 4, "{times}");
    assert!(
        times.contains("IVF2,Flat ") && times.contains(" MB"),
        "{times}"
    );
    let dims = svg("recall-vs-dim.svg");
    assert!(
        dims.contains(">PCA 16<") && dims.contains(">full<"),
        "{dims}"
    );
    // A second run finds every row in results.jsonl and recomputes nothing.
    let log = std::fs::read_to_string(out.join("results.jsonl")).unwrap();
    ok(&["bench", "run", "--grid", s(&grid), "--out", s(&out)]);
    assert_eq!(
        std::fs::read_to_string(out.join("results.jsonl")).unwrap(),
        log
    );
    // A narrower grid on the same folder reports only its own rows.
    let text = std::fs::read_to_string(&grid).unwrap();
    std::fs::write(&grid, text.replace(", \"majority_voting\"", "")).unwrap();
    ok(&["bench", "run", "--grid", s(&grid), "--out", s(&out)]);
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 4);
    assert!(rows.iter().all(|r| r["test_method"] == "hard_resize"));
}
