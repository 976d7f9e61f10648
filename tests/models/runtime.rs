//! The two backbone runtimes: tract and onnxruntime give the same feature maps (imported
//! EfficientNet-Lite0, a ResNet-18) and the same Recall@N on the corridor; bad onnxruntime
//! libraries are refused with an error naming the file and the fix; the runtime in use is
//! reported by `/v1/info` and `/metrics` of a real server.
//!
//! The onnxruntime parts SKIP with a message when its library is absent (set VGLOC_ORT_LIB
//! or run `vgloc runtime install onnxruntime`; CI does, in .ci/setup.d/20-onnxruntime.sh).

use crate::common;

use common::http::get;
use common::server::{fixture, start, test_config};
use common::{s, tmp};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use vgloc::aggregate::{AggregatorKind, AggregatorSpec};
use vgloc::dataset::{load_images, LoadOptions, Role};
use vgloc::eval::run::{evaluate, EvalOptions};
use vgloc::index::Metric;
use vgloc::model::runtime::{self, library, RuntimeChoice, RuntimeOptions, Threads};
use vgloc::model::zoo::{build_to, Arch, BuildOptions as ModelOptions};
use vgloc::model::{Backbone, BackboneOutput, ModelCard};
use vgloc::query::build::{build_database, BuildOptions};
use vgloc::query::extract::ExtractOptions;
use vgloc::query::Pipeline;
use vgloc::rng::Rng;

/// The library, or a SKIP line (a set but unusable VGLOC_ORT_LIB fails the test).
fn onnxruntime(test: &str) -> bool {
    match library::open() {
        Ok(_) => true,
        Err(library::LibraryError::NotFound { .. }) => {
            eprintln!("SKIP {test}: no onnxruntime library (set VGLOC_ORT_LIB or run `vgloc runtime install onnxruntime`)");
            false
        }
        Err(e) => panic!("VGLOC_ORT_LIB is set but unusable: {e}"),
    }
}

fn opts(choice: RuntimeChoice, threads: usize) -> RuntimeOptions {
    RuntimeOptions {
        choice,
        threads: Threads::fixed(threads),
    }
}

fn values(outs: Vec<BackboneOutput>) -> Vec<f32> {
    outs.into_iter()
        .flat_map(|o| match o {
            BackboneOutput::FeatureMap(m) => m.data,
            BackboneOutput::Descriptor(d) => d,
        })
        .collect()
}

/// Largest |tract − onnxruntime| and largest |tract| over a batch of `batch` random images
/// at `h`×`w`, each runtime at `threads` threads.
fn compare(model: &Path, (h, w): (usize, usize), batch: usize, threads: usize) -> (f64, f64) {
    let mut card = ModelCard::load_for(model).unwrap().unwrap();
    (card.preprocess.height, card.preprocess.width) = (h, w);
    let load = |c| runtime::load(model, card.clone(), &opts(c, threads)).unwrap();
    let (t, o): (Arc<dyn Backbone>, Arc<dyn Backbone>) =
        (load(RuntimeChoice::Tract), load(RuntimeChoice::Onnxruntime));
    assert_eq!(t.runtime().name(), "tract");
    assert_eq!(o.runtime().name(), "onnxruntime");
    let mut rng = Rng::new(7);
    let input: Vec<f32> = (0..batch * 3 * h * w).map(|_| rng.normal()).collect();
    let (a, b) = (t.run(&input, batch).unwrap(), o.run(&input, batch).unwrap());
    let shape = |v: &[BackboneOutput]| match &v[0] {
        BackboneOutput::FeatureMap(m) => vec![v.len(), m.channels, m.height, m.width],
        BackboneOutput::Descriptor(d) => vec![v.len(), d.len()],
    };
    assert_eq!(shape(&a), shape(&b), "output shapes differ");
    let (a, b) = (values(a), values(b));
    let diff = a
        .iter()
        .zip(&b)
        .fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64));
    let scale = a.iter().fold(0f64, |m, x| m.max(x.abs() as f64));
    (diff, scale)
}

/// float32 rounding through a deep network, relative to the largest output. Measured with
/// onnxruntime 1.32.0: ResNet-18 conv4 2.7e-5 of 29.4 (9e-7), EfficientNet-Lite0 3.8e-5 of
/// 20.0 (1.9e-6) at 120×160, 4.5e-5 of 19.6 (2.3e-6) at 240×320. A wrong padding, layout
/// or weight is off by 1e-2 or more.
const RELATIVE_TOLERANCE: f64 = 1e-5;

fn check(name: &str, model: &Path, size: (usize, usize), batch: usize, threads: usize) {
    let (diff, scale) = compare(model, size, batch, threads);
    eprintln!(
        "{name} {}×{} batch {batch}, {threads} thread(s): max |tract − onnxruntime| = {diff:.2e} (max |output| {scale:.2}, relative {:.2e})",
        size.0,
        size.1,
        diff / scale
    );
    assert!(scale > 0.0, "{name}: all-zero output");
    assert!(
        diff <= RELATIVE_TOLERANCE * scale,
        "{name}: max |tract − onnxruntime| = {diff:e} exceeds {RELATIVE_TOLERANCE:e} × {scale}"
    );
}

#[test]
fn both_runtimes_give_the_same_feature_maps() {
    if !onnxruntime("feature maps") {
        return;
    }
    let dir = tmp("maps");
    let resnet = build_to(
        "resnet18-conv4".parse::<Arch>().unwrap(),
        &ModelOptions::default(),
        &dir,
    )
    .unwrap();
    check("resnet18-conv4", &resnet, (120, 160), 2, 1);
    check("resnet18-conv4", &resnet, (96, 128), 1, 2);
    match common::lite0(dir.clone()) {
        Some(lite0) => {
            check("efficientnet-lite0", &lite0, (120, 160), 2, 1);
            check("efficientnet-lite0", &lite0, (240, 320), 1, 2);
        }
        None => eprintln!("SKIP efficientnet-lite0 half (see above)"),
    }
    let _ = std::fs::remove_dir_all(&dir);
}

fn corridor() -> Option<PathBuf> {
    common::shared(
        "data/corridor/derived_gmberton_pseudo_utm/images/test",
        Path::is_dir,
        "is absent (a fresh clone has no ../shared)",
    )
}

/// Recall@1,5,10 of GeM on the corridor, database and queries described on `choice`.
fn corridor_recalls(root: &Path, model: &Path, choice: RuntimeChoice) -> Vec<f64> {
    let card = ModelCard::load_for(model).unwrap().unwrap();
    let db_records = load_images(root, Role::Database, &LoadOptions::default()).unwrap();
    let queries = load_images(root, Role::Queries, &LoadOptions::default()).unwrap();
    let extract = ExtractOptions {
        runtime: opts(choice, 1),
        ..Default::default()
    };
    let build = BuildOptions {
        aggregator: AggregatorSpec {
            kind: AggregatorKind::Gem,
            ..Default::default()
        },
        pca_dim: None,
        metric: Metric::InnerProduct,
        extract: extract.clone(),
    };
    let db = build_database(model, card, db_records, &build).unwrap();
    let pipeline = Pipeline::open_with(db.meta.pipeline.clone(), None, &extract.runtime).unwrap();
    assert_eq!(pipeline.runtime().choice, choice);
    let eval = EvalOptions {
        threshold_m: 25.0,
        recall_at: vec![1, 5, 10],
        extract,
    };
    let r = evaluate(&db, &pipeline, &queries, &eval).unwrap().report;
    ["1", "5", "10"].iter().map(|n| r.recall_at[*n]).collect()
}

#[test]
fn both_runtimes_give_the_same_corridor_recalls() {
    let Some(root) = corridor() else {
        return;
    };
    if !onnxruntime("corridor recalls") {
        return;
    }
    let dir = tmp("corridor");
    let Some(model) = common::lite0(dir.clone()) else {
        return;
    };
    let t = corridor_recalls(&root, &model, RuntimeChoice::Tract);
    let o = corridor_recalls(&root, &model, RuntimeChoice::Onnxruntime);
    eprintln!("corridor GeM R@1,5,10: tract {t:?}, onnxruntime {o:?}");
    assert_eq!(t, o, "Recall@N differs between the runtimes");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `vgloc args` with VGLOC_ORT_LIB=`lib` and an empty cache: (success, stderr).
fn with_lib(lib: &Path, cache: &Path, args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_vgloc"))
        .args(args)
        .env("VGLOC_ORT_LIB", lib)
        .env_remove("ORT_DYLIB_PATH")
        .env_remove("VGLOC_RUNTIME")
        .env("VGLOC_CACHE", cache)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Compiles `c` into a shared library with the system C compiler (there wherever cargo
/// links); `None` when there is none.
fn c_library(dir: &Path, name: &str, c: &str) -> Option<PathBuf> {
    let src = dir.join(format!("{name}.c"));
    std::fs::write(&src, c).unwrap();
    let lib = dir.join(format!("{name}.so"));
    let ok = Command::new("cc")
        .args(["-shared", "-fPIC", "-o"])
        .arg(&lib)
        .arg(&src)
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        eprintln!("SKIP {name}: no C compiler (cc) to build the fake library");
    }
    ok.then_some(lib)
}

/// A library that says it is onnxruntime 1.9.0 (older than the 1.17 vgloc needs).
const OLD_ONNXRUNTIME: &str = r#"
typedef struct { const void* (*get_api)(unsigned); const char* (*version)(void); } Base;
static const void* get_api(unsigned v) { (void)v; return 0; }
static const char* version(void) { return "1.9.0"; }
static const Base base = { get_api, version };
const Base* OrtGetApiBase(void) { return &base; }
"#;

#[test]
fn bad_onnxruntime_libraries_are_refused_naming_the_file_and_the_fix() {
    let dir = tmp("badlib");
    let cache = dir.join("cache");
    common::build_tiny(&dir);
    let tiny = dir.join("tiny.onnx");
    let bench = |lib: &Path, runtime: &str| {
        with_lib(
            lib,
            &cache,
            &[
                "bench",
                "extract",
                "--model",
                s(&tiny),
                "--runtime",
                runtime,
                "--min-time",
                "0",
            ],
        )
    };
    let fix = "vgloc runtime install onnxruntime";
    let mut cases = vec![
        (dir.join("missing.so"), "does not exist"),
        (dir.clone(), "is not a file"),
    ];
    let text = dir.join("text.so");
    std::fs::write(&text, "not a library").unwrap();
    cases.push((text, "not a shared library"));
    // An ELF header for aarch64 (machine 183), or x86_64 (62) on an aarch64 machine.
    let other = if cfg!(target_arch = "aarch64") {
        62u16
    } else {
        183
    };
    let mut elf = b"\x7fELF\x02\x01\x01".to_vec();
    elf.resize(18, 0);
    elf.extend_from_slice(&other.to_le_bytes());
    elf.resize(64, 0);
    let foreign = dir.join("foreign.so");
    std::fs::write(&foreign, elf).unwrap();
    let name = if other == 183 { "aarch64" } else { "x86_64" };
    cases.push((foreign, name));
    if let Some(old) = c_library(&dir, "old", OLD_ONNXRUNTIME) {
        cases.push((old, "is version 1.9.0; vgloc needs onnxruntime ≥ 1.17"));
    }
    if let Some(none) = c_library(&dir, "none", "int not_onnxruntime(void) { return 1; }\n") {
        cases.push((none, "not onnxruntime (no OrtGetApiBase symbol)"));
    }
    for (lib, why) in &cases {
        let (ok, err) = bench(lib, "onnxruntime");
        assert!(!ok, "{} was accepted", lib.display());
        assert!(
            err.contains(why) && err.contains(fix) && err.contains(s(lib)),
            "{}: expected {why:?}, the path and {fix:?} in:\n{err}",
            lib.display()
        );
        assert!(!err.contains("panicked"), "{err}");
        // auto falls back to tract, saying why.
        let (ok, err) = bench(lib, "auto");
        assert!(ok, "auto with {} failed:\n{err}", lib.display());
        assert!(
            err.contains("using tract") && err.contains(why),
            "auto with {}:\n{err}",
            lib.display()
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn with_no_library_auto_is_tract_and_the_log_says_how_to_get_onnxruntime() {
    let dir = tmp("nolib");
    let city = dir.join("city");
    common::synth(&city, "6", ["96", "128"], "1");
    common::build_tiny(&dir);
    let out = Command::new(env!("CARGO_BIN_EXE_vgloc"))
        .args([
            "index",
            "--model",
            s(&dir.join("tiny.onnx")),
            "--aggregator",
            "gem",
        ])
        .args(["--database", s(&city), "--out", s(&dir.join("db.vgdb"))])
        .env_remove("VGLOC_ORT_LIB")
        .env_remove("ORT_DYLIB_PATH")
        .env_remove("VGLOC_RUNTIME")
        .env("VGLOC_CACHE", dir.join("empty-cache"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("using tract") && err.contains("vgloc runtime install onnxruntime"),
        "{err}"
    );
    assert!(err.contains("backbone loaded on tract"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `/v1/info` and the `/metrics` model info of a server on `choice`.
fn served_runtime(choice: RuntimeChoice) -> (String, String) {
    let mut cfg = test_config();
    cfg.runtime = choice;
    let addr = start(cfg);
    let info = get(addr, "/v1/info").json();
    let metrics = get(addr, "/metrics").text();
    let line = metrics
        .lines()
        .find(|l| l.starts_with("vgloc_model_info{"))
        .unwrap_or_default()
        .to_string();
    let t = &info["runtime_threads"];
    assert!(t["per_run"].as_u64().unwrap() >= 1 && t["solo"].as_u64() >= t["per_run"].as_u64());
    (info["runtime"].as_str().unwrap().to_string(), line)
}

#[test]
fn the_runtime_in_use_is_in_info_and_metrics() {
    let _ = fixture();
    let (rt, line) = served_runtime(RuntimeChoice::Tract);
    assert_eq!(rt, "tract");
    assert!(line.contains("runtime=\"tract\""), "{line}");
    if onnxruntime("/v1/info on onnxruntime") {
        let (rt, line) = served_runtime(RuntimeChoice::Onnxruntime);
        assert_eq!(rt, "onnxruntime");
        assert!(line.contains("runtime=\"onnxruntime\""), "{line}");
    }
}
