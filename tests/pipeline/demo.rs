//! `vgloc demo` end to end on a small city (12 places per district at 96×128, one training
//! epoch): the table has the untrained and the trained NetVLAD rows, the trained head is
//! written, and the demo ends with the command that serves the best database, which exists.
//! Skips when EfficientNet-Lite0 cannot be imported (no pip or no PyPI).

use crate::common;

use common::{fresh_dir, lite0, ok, s, tmp};

#[test]
fn the_demo_trains_a_head_and_prints_the_serve_command() {
    let dir = fresh_dir(tmp("demo"));
    let models = dir.join("models");
    // Imported here first, so that the skip is clear; the demo then finds it in --models.
    if lite0(models.clone()).is_none() {
        return;
    }
    let out = dir.join("run");
    let text = ok(&[
        "demo",
        "--out",
        s(&out),
        "--models",
        s(&models),
        "--places",
        "12",
        "--size",
        "96",
        "128",
        "--train-epochs",
        "1",
    ]);
    let labels: Vec<&str> = text
        .lines()
        .filter_map(|l| l.split("  ").next())
        .map(str::trim)
        .collect();
    for want in [
        "effnet-lite0 + NetVLAD-64",
        "effnet-lite0 + NetVLAD-64 trained",
        "effnet-lite0 + GeM",
        "random CNN + NetVLAD-64",
        "random CNN + GeM",
    ] {
        assert!(labels.contains(&want), "no row {want:?} in\n{text}");
    }
    assert!(out.join("netvlad.head.json").is_file());
    let serve = text
        .lines()
        .find(|l| l.contains("vgloc serve --db "))
        .unwrap_or_else(|| panic!("no serve command in\n{text}"));
    let db = serve
        .split("--db ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .unwrap();
    assert!(std::path::Path::new(db).is_file(), "{db} from {serve:?}");
    assert!(text.contains("http://127.0.0.1:8080/"), "{text}");
}
