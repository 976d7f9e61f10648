//! A released model served (issue 34): MegaLoc's checkpoint format (the small
//! `.safetensors` of `tests/fixtures/methods/`, written by `bench/parity/methods.py` from
//! MegaLoc's own code: DINOv2 + SALAD + the final Linear, random weights) imported by
//! `vgloc models import megaloc`, a city indexed with its head, and a real server on
//! 127.0.0.1 answering `POST /localize` with it; `/v1/info` names the model, the head and
//! the input fit, and the photo's own database image comes first.

use crate::common;

use common::{http::*, s, server::*, synth, tmp, vg};
use std::path::PathBuf;

#[test]
fn an_imported_megaloc_answers_localize() {
    let dir = tmp("megaloc");
    let weights = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/methods/megaloc.safetensors");
    let models = dir.join("models");
    // 96×128 photos resized to 98×126 (multiples of 14), as MegaLoc rounds them; the
    // fixture's 32-wide ViT has 2 attention heads (its JSON's `heads`).
    let (ok, out, err) = vg(&[
        "models",
        "import",
        "megaloc",
        "--weights",
        s(&weights),
        "--out",
        s(&models),
        "--resize",
        "98",
        "126",
        "--heads",
        "2",
    ]);
    assert!(ok, "{err}");
    let model = PathBuf::from(out.split_whitespace().nth(1).unwrap());
    let head = model.with_extension("head.json");
    let city = dir.join("city");
    synth(&city, "12", ["96", "128"], "4");
    let db = dir.join("megaloc.vgdb");
    let (ok, _, err) = vg(&[
        "index",
        "--model",
        s(&model),
        "--head",
        s(&head),
        "--database",
        s(&city),
        "--out",
        s(&db),
    ]);
    assert!(ok, "{err}");
    let addr = start(test_config_for(&db));
    let info = get(addr, "/v1/info").json();
    assert!(
        info["model"].as_str().unwrap().contains("megaloc"),
        "{info}"
    );
    assert!(
        info["aggregator"].as_str().unwrap().starts_with("salad"),
        "{info}"
    );
    // MegaLoc's fit: each photo resized, then rounded to multiples of 14.
    assert_eq!(info["input_fit"]["multiple"], 14, "{info}");
    // A database image sent as a photo finds itself first.
    let database = city.join("images/test/database");
    let mut photos: Vec<PathBuf> = std::fs::read_dir(&database)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    photos.sort();
    let photo = &photos[3];
    let v = localize_ok(addr, "?k=3", "image/jpeg", &std::fs::read(photo).unwrap());
    let top = &v["candidates"][0];
    let name = photo.file_name().unwrap().to_str().unwrap();
    assert!(
        top["path"].as_str().is_some_and(|p| p.ends_with(name)),
        "{name}: {v}"
    );
    assert_eq!(v["candidates"].as_array().unwrap().len(), 3);
    assert!(v["timings_ms"]["extract"].as_f64().unwrap() > 0.0, "{v}");
}
