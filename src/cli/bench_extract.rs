//! `vgloc bench extract`: backbone inference speed (ms per batch and per image, images/s,
//! GFLOP/s) of an ONNX model as the pipeline runs it, optionally side by side with
//! onnxruntime (a Python venv) on the same file, input tensor, batch, threads and timing
//! loop, with the largest difference between the two engines' outputs.

use crate::cli::index::PreprocessArgs;
use crate::model::tract::TractBackbone;
use crate::model::{Backbone, BackboneOutput};
use anyhow::{ensure, Context, Result};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

mod onnxruntime;
use onnxruntime::{check_python, onnxruntime, python};

/// `vgloc bench extract` arguments (intra-op threads: the global `--threads`).
#[derive(Debug, Clone, Args)]
pub struct BenchExtractArgs {
    /// The ONNX model (its sidecar `M.json` gives the input size unless `--resize`).
    #[arg(long)]
    pub model: PathBuf,
    /// Preprocessing overrides (only the input size matters for timing).
    #[command(flatten)]
    pub pre: PreprocessArgs,
    /// Images per run.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Repeat runs until at least this many seconds were timed.
    #[arg(long, default_value_t = 2.0)]
    pub min_time: f64,
    /// Seed of the synthetic input batch.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also run the model with onnxruntime and print the ratio and the output difference.
    #[arg(long)]
    pub compare_onnxruntime: bool,
    /// Python with onnxruntime and numpy (default: .venv-bench/bin/python if present, else python3).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Write the report as JSON.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
}

/// One engine's timings.
#[derive(Debug, Clone, Serialize)]
pub struct EngineRow {
    /// `vgloc` (tract) or `onnxruntime`.
    pub engine: String,
    /// Engine version, when known.
    pub version: Option<String>,
    /// Seconds to load the model; for vgloc this includes the checks and the 1-image plan
    /// that `TractBackbone::load` compiles, for onnxruntime the session's graph optimisation.
    pub load_s: f64,
    /// Seconds to compile the plan of this batch size after loading (0 when already done).
    pub compile_s: f64,
    /// The untimed first run, milliseconds.
    pub warmup_ms: f64,
    /// Timed runs.
    pub runs: usize,
    /// Mean milliseconds per run of one batch.
    pub ms_per_batch: f64,
    /// Median milliseconds per run (robust to a busy machine).
    pub ms_per_batch_median: f64,
    /// Fastest run, milliseconds.
    pub ms_per_batch_min: f64,
    /// `ms_per_batch / batch`.
    pub ms_per_image: f64,
    /// `1000 / ms_per_image`.
    pub images_per_s: f64,
    /// Counted FLOPs per second, in GFLOP/s, when the model's FLOPs are known.
    pub gflops_per_s: Option<f64>,
}

/// What `vgloc bench extract` measured.
#[derive(Debug, Clone, Serialize)]
pub struct ExtractReport {
    /// Model file.
    pub model: String,
    /// Model name from the sidecar.
    pub name: String,
    /// Input tensor shape `B×3×H×W`.
    pub input_shape: Vec<usize>,
    /// Output tensor shape for the whole batch (vgloc's).
    pub output_shape: Vec<usize>,
    /// Intra-op threads of both engines.
    pub threads: usize,
    /// Images per run.
    pub batch: usize,
    /// `--min-time`.
    pub min_time_s: f64,
    /// GFLOPs of one image at this input size (2 per multiply-add of Conv/MatMul/Gemm).
    pub gflops_per_image: Option<f64>,
    /// vgloc first, then onnxruntime if compared.
    pub rows: Vec<EngineRow>,
    /// onnxruntime ms/batch ÷ vgloc ms/batch (> 1: vgloc faster).
    pub ratio_ort_over_vgloc: Option<f64>,
    /// The same ratio of the medians (steadier on a busy machine).
    pub ratio_median_ort_over_vgloc: Option<f64>,
    /// Largest |vgloc − onnxruntime| over all output values.
    pub max_abs_diff: Option<f64>,
    /// Largest |value| of vgloc's output, for scale.
    pub max_abs_output: f64,
}

/// Per-run seconds → (mean, median, min), in milliseconds.
fn stats(secs: &[f64]) -> (f64, f64, f64) {
    let mut v: Vec<f64> = secs.iter().map(|s| s * 1e3).collect();
    v.sort_by(f64::total_cmp);
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let n = v.len();
    (mean, (v[(n - 1) / 2] + v[n / 2]) / 2.0, v[0])
}

/// A row from per-run seconds; the same arithmetic for both engines.
fn row(
    engine: &str,
    version: Option<String>,
    setup: (f64, f64, f64),
    secs: &[f64],
    batch: usize,
    gflops: Option<f64>,
) -> EngineRow {
    let (mean, median, min) = stats(secs);
    let ms_per_image = mean / batch as f64;
    EngineRow {
        engine: engine.into(),
        version,
        load_s: setup.0,
        compile_s: setup.1,
        warmup_ms: setup.2,
        runs: secs.len(),
        ms_per_batch: mean,
        ms_per_batch_median: median,
        ms_per_batch_min: min,
        ms_per_image,
        images_per_s: 1e3 / ms_per_image,
        gflops_per_s: gflops.map(|g| g * 1e3 / ms_per_image),
    }
}

/// The deterministic input: standard-normal values, like normalised pixels.
fn input_batch(len: usize, seed: u64) -> Vec<f32> {
    let mut rng = crate::rng::Rng::new(seed);
    (0..len).map(|_| rng.normal()).collect()
}

/// Runs `vgloc bench extract` and returns the report.
pub fn run(a: BenchExtractArgs) -> Result<ExtractReport> {
    ensure!(a.batch > 0, "--batch must be positive");
    ensure!(
        a.min_time.is_finite() && a.min_time >= 0.0,
        "--min-time must be a number of seconds ≥ 0"
    );
    let card = a.pre.card_for(&a.model)?;
    let py = python(&a);
    if a.compare_onnxruntime {
        check_python(&py)?;
    }
    let (b, p) = (a.batch, card.preprocess.clone());
    let threads = rayon::current_num_threads();
    let input_shape = vec![b, 3, p.height, p.width];
    let gflops = match crate::model::info::model_info(&a.model, Some((p.height, p.width))) {
        Ok(i) => Some(i.flops as f64 / 1e9),
        Err(e) => {
            eprintln!("note: no FLOP count for this model ({e:#}); GFLOP/s not shown");
            None
        }
    };
    let name = card.name.clone();
    eprintln!(
        "{name}: input {}, {threads} threads, timing ≥ {} s per engine",
        shape_str(&input_shape),
        a.min_time
    );

    // Set-up, not per-image time: parse + checks + plan(s), then one untimed run.
    let t = Instant::now();
    let backbone = TractBackbone::load(&a.model, card)?;
    let load_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    backbone.warm_up(b)?;
    let compile_s = t.elapsed().as_secs_f64();
    let input = input_batch(b * p.input_len(), a.seed);
    let t = Instant::now();
    let first = backbone.run(&input, b)?;
    let warmup_ms = t.elapsed().as_secs_f64() * 1e3;
    let (output_shape, output) = flatten(&first, b);
    let secs = time_runs(a.min_time, || backbone.run(&input, b).map(|_| ()))?;
    let mut rows = vec![row(
        "vgloc",
        Some("tract-onnx 0.23".into()),
        (load_s, compile_s, warmup_ms),
        &secs,
        b,
        gflops,
    )];
    eprintln!("vgloc: {:.2} ms/batch", rows[0].ms_per_batch);
    let max_abs_output = output.iter().fold(0f64, |m, v| m.max(v.abs() as f64));
    let mut report = ExtractReport {
        model: a.model.display().to_string(),
        name,
        input_shape,
        output_shape,
        threads,
        batch: b,
        min_time_s: a.min_time,
        gflops_per_image: gflops,
        rows: Vec::new(),
        ratio_ort_over_vgloc: None,
        ratio_median_ort_over_vgloc: None,
        max_abs_diff: None,
        max_abs_output,
    };
    if a.compare_onnxruntime {
        let (ort, diff) = onnxruntime(&a, &py, &report, &input, &output, gflops)?;
        report.ratio_ort_over_vgloc = Some(ort.ms_per_batch / rows[0].ms_per_batch);
        report.ratio_median_ort_over_vgloc =
            Some(ort.ms_per_batch_median / rows[0].ms_per_batch_median);
        report.max_abs_diff = Some(diff);
        rows.push(ort);
    }
    report.rows = rows;
    print_table(&report)?;
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(report)
}

/// Runs `f` until `min_time` seconds have passed (at least once); seconds of each run.
fn time_runs(min_time: f64, mut f: impl FnMut() -> Result<()>) -> Result<Vec<f64>> {
    let (start, mut secs) = (Instant::now(), Vec::new());
    loop {
        let t = Instant::now();
        f()?;
        secs.push(t.elapsed().as_secs_f64());
        if start.elapsed().as_secs_f64() >= min_time {
            return Ok(secs);
        }
    }
}

/// The batch's outputs as one tensor: its shape and row-major values.
fn flatten(outs: &[BackboneOutput], batch: usize) -> (Vec<usize>, Vec<f32>) {
    let mut shape = vec![batch];
    let mut data = Vec::new();
    for o in outs {
        let (dims, values) = match o {
            BackboneOutput::FeatureMap(f) => (vec![f.channels, f.height, f.width], &f.data),
            BackboneOutput::Descriptor(d) => (vec![d.len()], d),
        };
        if shape.len() == 1 {
            shape.extend(dims);
        }
        data.extend_from_slice(values);
    }
    (shape, data)
}

fn shape_str(s: &[usize]) -> String {
    s.iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("×")
}

fn print_table(r: &ExtractReport) -> std::io::Result<()> {
    let gf = r.gflops_per_image.map_or("?".into(), |g| format!("{g:.2}"));
    outln!(
        "{} ({}): input {}, output {}, {} threads, {gf} GFLOP/image",
        r.name,
        r.model,
        shape_str(&r.input_shape),
        shape_str(&r.output_shape),
        r.threads
    )?;
    outln!("engine        load s compile s  runs  ms/batch    median       min  ms/image images/s  GFLOP/s")?;
    for e in &r.rows {
        let gfs = e.gflops_per_s.map_or("-".into(), |g| format!("{g:.1}"));
        outln!(
            "{:<12} {:>7.2} {:>9.2} {:>5} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>8.2} {:>8}",
            e.engine,
            e.load_s,
            e.compile_s,
            e.runs,
            e.ms_per_batch,
            e.ms_per_batch_median,
            e.ms_per_batch_min,
            e.ms_per_image,
            e.images_per_s,
            gfs
        )?;
    }
    if let (Some(ratio), Some(diff)) = (r.ratio_ort_over_vgloc, r.max_abs_diff) {
        let med = r.ratio_median_ort_over_vgloc.unwrap_or(f64::NAN);
        outln!("onnxruntime ms / vgloc ms: {ratio:.2} mean, {med:.2} median (> 1: vgloc faster)")?;
        outln!(
            "outputs: max |vgloc - onnxruntime| = {diff:.3e} (max |output| {:.3})",
            r.max_abs_output
        )?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_are_mean_median_min_in_ms() {
        assert_eq!(stats(&[0.003, 0.001, 0.002, 0.010]), (4.0, 2.5, 1.0));
        assert_eq!(stats(&[0.002, 0.001, 0.009]), (4.0, 2.0, 1.0));
    }
}
