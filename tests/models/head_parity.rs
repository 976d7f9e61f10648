//! vgloc's heads against the original PyTorch modules (issue 33 item 7): each fixture in
//! `tests/fixtures/parity/` was written by `bench/parity/heads.py` from the original
//! repository's own code (random weights under its state-dict names, a fixed non-square
//! input, its output). The head is built at the fixture's sizes, loads those weights by name
//! (strictly: every tensor used, every shape checked), and must give the same descriptors
//! within 1e-5 with the same parameter count.

use std::path::PathBuf;

use base64::Engine;
use serde_json::Value;
use vgloc::aggregate::{
    Aggregator, Boq, BoqShape, ConvAp, Gem, L2Mode, Linear, MixVpr, MixVprShape, Salad, SaladShape,
};
use vgloc::model::FeatureMap;
use vgloc::trainable::Layer;

/// A fixture's JSON.
fn fixture(name: &str) -> Value {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join(format!("tests/fixtures/parity/{name}.json"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&text).unwrap()
}

/// A `{"shape", "f32le"}` tensor.
fn tensor(v: &Value) -> (Vec<usize>, Vec<f32>) {
    let shape: Vec<usize> = (v["shape"].as_array().unwrap().iter())
        .map(|d| d.as_u64().unwrap() as usize)
        .collect();
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(v["f32le"].as_str().unwrap())
        .unwrap();
    let data: Vec<f32> = (bytes.chunks_exact(4))
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    assert_eq!(data.len(), shape.iter().product::<usize>());
    (shape, data)
}

/// The fixture's parameters with `rename` applied to their names.
fn params(f: &Value, rename: impl Fn(&str) -> String) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    (f["params"].as_object().unwrap().iter())
        .map(|(name, v)| {
            let (shape, data) = tensor(v);
            (rename(name), shape, data)
        })
        .collect()
}

fn cfg(f: &Value, path: &[&str]) -> usize {
    let v = path.iter().fold(&f["config"], |v, k| &v[*k]);
    v.as_u64().unwrap_or_else(|| panic!("config {path:?}")) as usize
}

/// Loads the fixture's weights into `head`, runs it on the fixture's input and compares.
fn check(name: &str, mut head: Aggregator, rename: impl Fn(&str) -> String) {
    let f = fixture(name);
    head.load_named(&params(&f, rename))
        .unwrap_or_else(|e| panic!("{name}: {e:#}"));
    let count: usize = head.params().iter().map(|p| p.values.len()).sum();
    assert_eq!(
        count as u64,
        f["param_count"].as_u64().unwrap(),
        "{name}: parameters"
    );
    let (shape, input) = tensor(&f["input"]);
    let (want_shape, want) = tensor(&f["output"]);
    let (c, h, w) = (shape[1], shape[2], shape[3]);
    let mut got = Vec::new();
    for m in input.chunks_exact(c * h * w) {
        let map = FeatureMap::new(c, h, w, m.to_vec()).unwrap();
        got.extend(head.aggregate(&map).unwrap());
    }
    assert_eq!(got.len(), want.len(), "{name}: output {want_shape:?}");
    let err = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(err < 1e-5, "{name}: max |vgloc - original| = {err}");
}

fn same(n: &str) -> String {
    n.to_string()
}

#[test]
fn salad_equals_the_original() {
    let f = fixture("salad");
    let shape = SaladShape {
        clusters: cfg(&f, &["num_clusters"]),
        cluster_dim: cfg(&f, &["cluster_dim"]),
        token_dim: cfg(&f, &["token_dim"]),
        hidden: cfg(&f, &["hidden_dim"]),
        out_dim: None,
        dropout: 0.3,
    };
    let head = Salad::new(cfg(&f, &["num_channels"]), shape, 1).unwrap();
    check("salad", Aggregator::Salad(head), same);
}

#[test]
fn megaloc_head_equals_the_original() {
    let f = fixture("megaloc");
    let a = |k: &str| cfg(&f, &["agg_config", k]);
    let shape = SaladShape {
        clusters: a("num_clusters"),
        cluster_dim: a("cluster_dim"),
        token_dim: a("token_dim"),
        hidden: a("mlp_dim"),
        out_dim: Some(cfg(&f, &["feat_dim"])),
        dropout: 0.3,
    };
    let head = Salad::new(a("num_channels"), shape, 1).unwrap();
    // MegaLoc's Aggregator holds SALAD's layers under `agg.` and its final `linear`.
    let rename = |n: &str| n.strip_prefix("agg.").unwrap_or(n).to_string();
    check("megaloc", Aggregator::Salad(head), rename);
}

#[test]
fn mixvpr_equals_the_original() {
    let f = fixture("mixvpr");
    let shape = MixVprShape {
        out_channels: cfg(&f, &["out_channels"]),
        out_rows: cfg(&f, &["out_rows"]),
        depth: cfg(&f, &["mix_depth"]),
        mlp_ratio: cfg(&f, &["mlp_ratio"]) as f32,
    };
    let (c, h, w) = (
        cfg(&f, &["in_channels"]),
        cfg(&f, &["in_h"]),
        cfg(&f, &["in_w"]),
    );
    let head = MixVpr::new(c, h, w, shape, 1).unwrap();
    check("mixvpr", Aggregator::Mixvpr(head), same);
}

#[test]
fn convap_equals_the_original() {
    let f = fixture("convap");
    let k = |n: &str| cfg(&f, &[n]);
    let head = ConvAp::new(k("in_channels"), k("out_channels"), k("s1"), k("s2"), 1).unwrap();
    check("convap", Aggregator::Convap(head), same);
}

#[test]
fn cosplace_gem_fc_equals_the_original() {
    let f = fixture("cosplace_gem_fc");
    let (c, d) = (cfg(&f, &["features_dim"]), cfg(&f, &["fc_output_dim"]));
    let head = Gem {
        p: 3.0,
        l2: L2Mode::BeforePool,
        fc: Some(Linear::init(c, d, 1).unwrap()),
    };
    // GeoLocalizationNet.aggregation: L2Norm, GeM (`.1.p`), Flatten, Linear (`.3`), L2Norm.
    let rename = |n: &str| match n {
        "aggregation.1.p" => "p".to_string(),
        other => other.replace("aggregation.3.", "fc."),
    };
    check("cosplace_gem_fc", Aggregator::Gem(head), rename);
}

fn boq(name: &str) {
    let f = fixture(name);
    let shape = BoqShape {
        proj_channels: cfg(&f, &["proj_channels"]),
        queries: cfg(&f, &["num_queries"]),
        layers: cfg(&f, &["num_layers"]),
        rows: cfg(&f, &["row_dim"]),
    };
    let (c, heads) = (cfg(&f, &["in_channels"]), cfg(&f, &["nheads"]));
    let head = match shape.proj_channels >= 64 {
        // The original's rule (proj / 64 heads) where it gives the fixture's heads.
        true => Boq::new(c, shape, 1).unwrap(),
        false => Boq::with_heads(c, shape, heads, 1).unwrap(),
    };
    check(name, Aggregator::Boq(head), same);
}

#[test]
fn boq_equals_the_original() {
    boq("boq");
    boq("boq_1head");
}

/// The fixture's MixVPR sizes for 5 × `w` maps.
fn mixvpr_5_by(w: usize) -> MixVpr {
    let shape = MixVprShape {
        out_channels: 8,
        out_rows: 3,
        depth: 2,
        mlp_ratio: 1.0,
    };
    MixVpr::new(16, 5, w, shape, 1).unwrap()
}

#[test]
fn a_checkpoint_of_another_shape_or_head_is_refused_by_name() {
    let f = fixture("mixvpr");
    let tensors = params(&f, same);
    // Built for another map size: the mixers' weights differ in shape.
    let mut other = mixvpr_5_by(6);
    let before = other.clone();
    let e = format!("{:#}", other.load_named(&tensors).unwrap_err());
    assert!(
        e.contains("mix.0.mix.0.weight") && e.contains("[35]") && e.contains("[30]"),
        "{e}"
    );
    assert_eq!(other, before, "a refused load changes nothing");
    // SALAD's weights offered to MixVPR: the first missing name is named.
    let salad = params(&fixture("salad"), same);
    let e = format!("{:#}", other.load_named(&salad).unwrap_err());
    assert!(e.contains("no tensor mix.0.mix.0.weight"), "{e}");
    // A tensor the head lacks.
    let mut extra = tensors.clone();
    extra.push(("aggregator.extra".into(), vec![1], vec![0.0]));
    let mut head = mixvpr_5_by(7);
    let e = format!("{:#}", head.load_named(&extra).unwrap_err());
    assert!(e.contains("aggregator.extra"), "{e}");
}
