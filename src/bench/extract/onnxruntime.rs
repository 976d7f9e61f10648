//! The Python onnxruntime side of `vgloc bench extract --compare-onnxruntime`: the bench
//! venv's Python runs `bench/ort_bench.py` on the same file (re-declared at the run's input size),
//! input tensor, batch, threads and timing loop, and hands back its timings and output.

use super::shared::{shape_str, BenchExtractArgs, ExtractReport};
use crate::index::npy;
use crate::model::runtime::onnxruntime::declare_input_shape;
use anyhow::{bail, ensure, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

/// The onnxruntime side, run by `--compare-onnxruntime`.
const ORT_SCRIPT: &str = include_str!("../../../bench/ort_bench.py");

/// What to tell a user whose Python lacks onnxruntime.
const ORT_HINT: &str =
    "python3 -m venv .venv-bench && .venv-bench/bin/pip install onnxruntime numpy";

/// The Python to run: `--python`, else the bench venv, else `python3` (as `bench index`).
pub(super) fn python(a: &BenchExtractArgs) -> PathBuf {
    let venv = Some(PathBuf::from(".venv-bench/bin/python")).filter(|v| v.exists());
    a.python
        .clone()
        .or(venv)
        .unwrap_or_else(|| "python3".into())
}

/// Fails early, before minutes of timing, when the Python or its packages are missing.
pub(super) fn check_python(py: &Path) -> Result<()> {
    let out = Command::new(py)
        .args(["-c", "import onnxruntime, numpy"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
    match out {
        Ok(s) if s.success() => Ok(()),
        Ok(_) => bail!(
            "{} cannot import onnxruntime and numpy; install them with: {ORT_HINT} (then pass --python .venv-bench/bin/python)",
            py.display()
        ),
        Err(e) => bail!(
            "cannot run python {} ({e}); create the bench venv with: {ORT_HINT}",
            py.display()
        ),
    }
}

/// Removes the scratch folder however the comparison ends.
struct Scratch(PathBuf);

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// One run of the Python side: its set-up, per-run seconds and output.
pub(super) struct PythonRun {
    /// `onnxruntime X.Y.Z`.
    pub version: Option<String>,
    /// Seconds to create the session.
    pub load_s: f64,
    /// The untimed first run, milliseconds.
    pub warmup_ms: f64,
    /// Seconds of each timed run.
    pub secs: Vec<f64>,
    /// Output values, row-major.
    pub output: Vec<f32>,
}

/// Runs the model in Python onnxruntime with `r`'s input shape and threads for `a.min_time`.
pub(super) fn python_onnxruntime(
    a: &BenchExtractArgs,
    py: &Path,
    r: &ExtractReport,
    input: &[f32],
) -> Result<PythonRun> {
    let dir = Scratch(std::env::temp_dir().join(format!("vgloc-bench-ort-{}", std::process::id())));
    let dir = &dir.0;
    std::fs::create_dir_all(dir)?;
    let script = dir.join("ort_bench.py");
    std::fs::write(&script, ORT_SCRIPT)?;
    let (inp, outp) = (dir.join("input.npy"), dir.join("output.npy"));
    // .npy here is 2-D: one row per image; the script reshapes to B×3×H×W.
    npy::write_f32(&inp, input, r.batch, input.len() / r.batch)?;
    let dims: Vec<String> = r.input_shape.iter().map(|d| d.to_string()).collect();
    let model = with_input_shape(&a.model, &r.input_shape, &dir.join("model.onnx"))?;
    eprintln!(
        "running Python onnxruntime with {} ({} threads)",
        py.display(),
        r.threads
    );
    let out = Command::new(py)
        .arg(&script)
        .arg("--model")
        .arg(&model)
        .arg("--input")
        .arg(&inp)
        .arg("--shape")
        .arg(dims.join(","))
        .arg("--output")
        .arg(&outp)
        .args(["--threads", &r.threads.to_string()])
        .args(["--min-time", &a.min_time.to_string()])
        .stderr(Stdio::inherit())
        .output()
        .with_context(|| format!("running {}", py.display()))?;
    if !out.status.success() {
        bail!(
            "the onnxruntime benchmark with {} failed ({}): see its error above",
            py.display(),
            out.status
        );
    }
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().rev().find(|l| l.starts_with('{'));
    let j: serde_json::Value = serde_json::from_str(line.context("onnxruntime printed no JSON")?)
        .context("parsing the onnxruntime JSON")?;
    let secs: Vec<f64> =
        serde_json::from_value(j["seconds"].clone()).context("onnxruntime JSON has no seconds")?;
    ensure!(!secs.is_empty(), "onnxruntime timed no run");
    let f = |k: &str| j[k].as_f64().unwrap_or(f64::NAN);
    let theirs = npy::read_f32(&outp)?;
    let shape: Vec<usize> = serde_json::from_value(j["output_shape"].clone()).unwrap_or_default();
    ensure!(
        shape == r.output_shape,
        "onnxruntime's output shape {} differs from vgloc's {}",
        shape_str(&shape),
        shape_str(&r.output_shape)
    );
    Ok(PythonRun {
        version: j["version"].as_str().map(String::from),
        load_s: f("load_s"),
        warmup_ms: f("warmup_s") * 1e3,
        secs,
        output: theirs.data,
    })
}

/// `path` itself when its declared input fits `shape` (or is symbolic); else a copy at `out`
/// that declares `shape` (see [`declare_input_shape`]).
fn with_input_shape(path: &Path, shape: &[usize], out: &Path) -> Result<PathBuf> {
    use prost::Message;
    let mut m = crate::model::onnx_build::load_model(path)?;
    if !declare_input_shape(&mut m, shape)? {
        return Ok(path.to_path_buf());
    }
    std::fs::write(out, m.encode_to_vec()).with_context(|| format!("writing {}", out.display()))?;
    eprintln!(
        "note: {} declares another input size; onnxruntime runs a copy declaring {}",
        path.display(),
        shape_str(shape)
    );
    Ok(out.to_path_buf())
}
