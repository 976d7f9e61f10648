//! `vgloc bench extract`: the JSON report of the tiny model is self-consistent, and bad
//! input (model, size, Python) fails with a message that says what to do. No timing
//! thresholds; onnxruntime is not needed, except by the tests that skip (saying so) without
//! its library or a Python that imports it.

use crate::common;

use common::{build_tiny, fails, ok, s, tmp};
use serde_json::Value;

#[test]
fn tiny_model_report_is_consistent() {
    let dir = tmp("tiny");
    build_tiny(&dir);
    let model = dir.join("tiny.onnx");
    let json = dir.join("r.json");
    let out = ok(&[
        "--threads",
        "1",
        "bench",
        "extract",
        "--model",
        s(&model),
        "--batch",
        "2",
        "--min-time",
        "0.05",
        "--runtime",
        "tract",
        "--json",
        s(&json),
    ]);
    assert!(out.contains("ms/batch") && out.contains("tract"), "{out}");
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(r["batch"], 2);
    assert_eq!(r["threads"], 1);
    let input: Vec<u64> = r["input_shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap())
        .collect();
    assert_eq!(input, [2, 3, 120, 160], "the tiny sidecar's size");
    // The output shape is the one `models info` reports for one image, with batch 2.
    let info: Value = serde_json::from_str(&ok(&["models", "info", s(&model), "--json"])).unwrap();
    let mut expect = info["output_shape"].as_array().unwrap().clone();
    expect[0] = Value::from(2);
    assert_eq!(r["output_shape"].as_array().unwrap(), &expect);
    let rows = r["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 1, "only tract with --runtime tract");
    let row = &rows[0];
    assert_eq!(row["engine"], "tract");
    assert_eq!(
        (row["streams"].as_u64(), row["threads"].as_u64()),
        (Some(1), Some(1))
    );
    let f = |k: &str| row[k].as_f64().unwrap_or_else(|| panic!("{k} in {row}"));
    assert!(row["runs"].as_u64().unwrap() >= 1);
    assert!(f("ms_per_batch") > 0.0 && f("ms_per_batch_min") > 0.0);
    assert!(f("ms_per_batch_min") <= f("ms_per_batch_median"));
    assert!((f("ms_per_image") * 2.0 - f("ms_per_batch")).abs() < 1e-9 * f("ms_per_batch"));
    assert!((f("images_per_s") * f("ms_per_image") - 1000.0).abs() < 1e-6);
    assert!(f("load_s") >= 0.0 && f("compile_s") >= 0.0 && f("warmup_ms") > 0.0);
    let gflops = r["gflops_per_image"].as_f64().unwrap();
    assert!((gflops - info["flops"].as_f64().unwrap() * 1e-9).abs() < 1e-9);
    assert!((f("gflops_per_s") - gflops * f("images_per_s")).abs() < 1e-6 * f("gflops_per_s"));
    assert!(r["max_abs_output"].as_f64().unwrap() > 0.0);
    assert!(row["max_abs_diff"].is_null() && row["median_over_python"].is_null());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_model_and_size_are_explained() {
    let dir = tmp("bad");
    let e = fails(&["bench", "extract", "--model", s(&dir.join("nope.onnx"))]);
    assert!(e.contains("does not exist"), "{e}");
    build_tiny(&dir);
    let model = dir.join("tiny.onnx");
    let e = fails(&[
        "bench",
        "extract",
        "--model",
        s(&model),
        "--resize",
        "0",
        "64",
    ]);
    assert!(e.contains("out of range"), "{e}");
    let e = fails(&["bench", "extract", "--model", s(&model), "--batch", "0"]);
    assert!(e.contains("--batch"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn missing_python_gives_the_install_hint() {
    let dir = tmp("nopy");
    build_tiny(&dir);
    let e = fails(&[
        "bench",
        "extract",
        "--model",
        s(&dir.join("tiny.onnx")),
        "--compare-onnxruntime",
        "--python",
        "/nonexistent/python",
    ]);
    assert!(e.contains("pip install onnxruntime numpy"), "{e}");
    assert!(!e.contains("panicked"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// With onnxruntime's library present (VGLOC_ORT_LIB; CI installs it), `--runtime auto`
/// times both runtimes on the same input, and `--parallel` adds the throughput layout.
#[test]
fn auto_times_both_runtimes_when_the_library_is_there() {
    if vgloc::model::runtime::library::open().is_err() {
        eprintln!("SKIP: no onnxruntime library (set VGLOC_ORT_LIB or run `vgloc runtime install onnxruntime`)");
        return;
    }
    let dir = tmp("both");
    build_tiny(&dir);
    let json = dir.join("r.json");
    let model = dir.join("tiny.onnx");
    ok(&[
        "--threads",
        "2",
        "bench",
        "extract",
        "--model",
        s(&model),
        "--min-time",
        "0.05",
        "--rounds",
        "2",
        "--parallel",
        "--json",
        s(&json),
    ]);
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = r["rows"].as_array().unwrap();
    let engines: Vec<&str> = rows.iter().map(|r| r["engine"].as_str().unwrap()).collect();
    assert_eq!(
        engines,
        ["tract", "onnxruntime", "tract×2", "onnxruntime×2"]
    );
    for row in rows {
        assert!(row["runs"].as_u64().unwrap() >= 2, "two rounds: {row}");
        if row["engine"] != "tract" {
            let d = row["max_abs_diff"].as_f64().unwrap();
            assert!(d <= 1e-4 * r["max_abs_output"].as_f64().unwrap(), "{row}");
        }
    }
    assert_eq!(rows[2]["threads"], 1);
    assert_eq!(rows[2]["streams"], 2);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A Python with onnxruntime and numpy: `VGLOC_TEST_PYTHON`, `.venv-bench` (what
/// `bench/backbones.sh` makes) or `python3`, the first that imports both.
fn python_with_onnxruntime() -> Option<String> {
    let candidates = [
        std::env::var("VGLOC_TEST_PYTHON").ok(),
        Some(format!(
            "{}/.venv-bench/bin/python",
            env!("CARGO_MANIFEST_DIR")
        )),
        Some("python3".to_string()),
    ];
    candidates.into_iter().flatten().find(|p| {
        std::process::Command::new(p)
            .args(["-c", "import onnxruntime, numpy"])
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

/// Compared with Python onnxruntime over several rounds, every single-stream vgloc row
/// gets both ratios (over all runs, and the median of same-round ratios), Python's row its
/// own timings, and Python's output agrees with tract's to float32 rounding.
#[test]
fn python_comparison_reports_both_ratios_per_row() {
    let Some(py) = python_with_onnxruntime() else {
        eprintln!("SKIP: no Python with onnxruntime and numpy (VGLOC_TEST_PYTHON, .venv-bench or python3)");
        return;
    };
    let dir = tmp("python");
    build_tiny(&dir);
    let json = dir.join("r.json");
    ok(&[
        "--threads",
        "1",
        "bench",
        "extract",
        "--model",
        s(&dir.join("tiny.onnx")),
        "--min-time",
        "0.05",
        "--rounds",
        "3",
        "--runtime",
        "tract",
        "--compare-onnxruntime",
        "--python",
        &py,
        "--json",
        s(&json),
    ]);
    let r: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = r["rows"].as_array().unwrap();
    let engines: Vec<&str> = rows.iter().map(|r| r["engine"].as_str().unwrap()).collect();
    assert_eq!(engines, ["tract", "python-onnxruntime"]);
    let (vgloc, python) = (&rows[0], &rows[1]);
    for key in ["median_over_python", "round_ratio_over_python"] {
        let v = vgloc[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} in {vgloc}"));
        assert!(v.is_finite() && v > 0.0, "{key} = {v}");
        assert!(
            python[key].is_null(),
            "Python is not compared with itself: {python}"
        );
    }
    assert!(
        python["runs"].as_u64().unwrap() >= 3,
        "three rounds: {python}"
    );
    let d = python["max_abs_diff"].as_f64().unwrap();
    assert!(
        d <= 1e-4 * r["max_abs_output"].as_f64().unwrap().max(1.0),
        "{python}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
