//! `vgloc bench extract`: backbone inference speed (ms per batch and per image, images/s,
//! GFLOP/s) of an ONNX model as the pipeline runs it, on each runtime (tract, and
//! onnxruntime when its library is found), optionally side by side with Python onnxruntime
//! (a venv) on the same file, input tensor, batch, threads and timing loop, with the largest
//! difference of each engine's output from tract's. `--rounds` interleaves the engines so
//! that a busy machine slows them alike, and the ratio to Python is also taken within each
//! round (its median over rounds is immune to drift between minutes); `--parallel` adds each runtime's throughput layout
//! (`--threads` single-threaded runs at once).

use crate::model::runtime::{RuntimeChoice, RuntimeKind};
use crate::model::ModelCard;
use anyhow::{ensure, Context, Result};
use std::time::Instant;

mod engines;
mod onnxruntime;
mod shared;
use engines::{load_engine, max_abs_diff, runtimes, time_streams, Engine};
use onnxruntime::{check_python, python, python_onnxruntime};
use shared::{flatten, shape_str};
pub use shared::{BenchExtractArgs, EngineRow, ExtractReport};

/// Per-run seconds → (mean, median, min), in milliseconds.
fn stats(secs: &[f64]) -> (f64, f64, f64) {
    let mut v: Vec<f64> = secs.iter().map(|s| s * 1e3).collect();
    v.sort_by(f64::total_cmp);
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let n = v.len();
    (mean, (v[(n - 1) / 2] + v[n / 2]) / 2.0, v[0])
}

/// A row from an engine's per-run seconds; the same arithmetic for every engine.
fn row(e: &Engine, batch: usize, gflops: Option<f64>) -> EngineRow {
    let (mean, median, min) = stats(&e.secs);
    let ms_per_image = mean / batch as f64;
    let images_per_s = if e.streams == 1 {
        1e3 / ms_per_image
    } else {
        (e.secs.len() * batch) as f64 / e.wall_s
    };
    EngineRow {
        engine: e.label.clone(),
        version: e.version.clone(),
        streams: e.streams,
        threads: e.threads,
        load_s: e.setup.0,
        compile_s: e.setup.1,
        warmup_ms: e.setup.2,
        runs: e.secs.len(),
        ms_per_batch: mean,
        ms_per_batch_median: median,
        ms_per_batch_min: min,
        ms_per_image,
        images_per_s,
        gflops_per_s: gflops.map(|g| g * images_per_s),
        median_over_python: None,
        round_ratio_over_python: None,
        max_abs_diff: None,
    }
}

/// The median of `a[i] / b[i]` over the rounds both timed.
fn round_ratio(a: &[f64], b: &[f64]) -> Option<f64> {
    let mut r: Vec<f64> = a.iter().zip(b).map(|(x, y)| x / y).collect();
    if r.is_empty() {
        return None;
    }
    r.sort_by(f64::total_cmp);
    let n = r.len();
    Some((r[(n - 1) / 2] + r[n / 2]) / 2.0)
}

/// The deterministic input: standard-normal values, like normalised pixels.
fn input_batch(len: usize, seed: u64) -> Vec<f32> {
    let mut rng = crate::rng::Rng::new(seed);
    (0..len).map(|_| rng.normal()).collect()
}

/// Runs `vgloc bench extract` on `a.model` and returns the report. `card` (the sidecar with
/// the preprocessing flags applied) and `runtime` (the runtimes to time) resolve the flags
/// the CLI shares with other commands; the harness calls each when it needs it, so errors
/// come in the same order as when it read those flags itself.
pub fn run(
    a: BenchExtractArgs,
    card: impl FnOnce() -> Result<ModelCard>,
    runtime: impl FnOnce() -> Result<RuntimeChoice>,
) -> Result<ExtractReport> {
    ensure!(a.batch > 0, "--batch must be positive");
    ensure!(a.rounds > 0, "--rounds must be positive");
    ensure!(
        a.min_time.is_finite() && a.min_time >= 0.0,
        "--min-time must be a number of seconds ≥ 0"
    );
    let card = card()?;
    let py = python(&a);
    if a.compare_onnxruntime {
        check_python(&py)?;
    }
    let (b, p) = (a.batch, card.preprocess.clone());
    let threads = rayon::current_num_threads();
    let input_shape = vec![b, 3, p.height, p.width];
    let gflops = gflops_per_image(&a, &card);
    let name = card.name.clone();
    eprintln!(
        "{name}: input {}, {threads} threads, timing ≥ {} s per engine, {} round(s)",
        shape_str(&input_shape),
        a.min_time,
        a.rounds
    );
    let input = input_batch(b * p.input_len(), a.seed);
    let mut engines = load_engines(&a, &card, runtime()?, threads, &input)?;
    let first = engines[0].backbone.as_ref().expect("loaded");
    let (output_shape, _) = flatten(&first.run(&input, b)?);
    let max_abs_output = engines[0]
        .output
        .iter()
        .fold(0f64, |m, v| m.max(v.abs() as f64));
    let mut report = ExtractReport {
        model: a.model.display().to_string(),
        name,
        input_shape,
        output_shape,
        threads,
        batch: b,
        min_time_s: a.min_time,
        rounds: a.rounds,
        gflops_per_image: gflops,
        rows: Vec::new(),
        max_abs_output,
    };
    let python_engine = time_rounds(&a, &py, &report, &input, &mut engines)?;
    engines.extend(python_engine);
    report.rows = compare(&engines, b, gflops);
    print_table(&report)?;
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(report)
}

/// The model's GFLOPs per image (a whole-clip model's count is per clip of F frames: per
/// image, its share); `None`, with a note, when it cannot be counted.
fn gflops_per_image(a: &BenchExtractArgs, card: &ModelCard) -> Option<f64> {
    let p = &card.preprocess;
    match crate::model::info::model_info(&a.model, Some((p.height, p.width))) {
        Ok(i) => Some(
            i.flops as f64
                / 1e9
                / card.transformer.and_then(|t| t.clip_frames()).unwrap_or(1) as f64,
        ),
        Err(e) => {
            eprintln!("note: no FLOP count for this model ({e:#}); GFLOP/s not shown");
            None
        }
    }
}

/// Each runtime of `choice` with all threads in one run, then (`--parallel`) its
/// throughput layout.
fn load_engines(
    a: &BenchExtractArgs,
    card: &ModelCard,
    choice: RuntimeChoice,
    threads: usize,
    input: &[f32],
) -> Result<Vec<Engine>> {
    let kinds = runtimes(choice);
    let mut engines = Vec::new();
    for &k in &kinds {
        engines.push(load_engine(a, card, k, (1, threads), input)?);
    }
    if a.parallel && threads > 1 {
        for &k in &kinds {
            engines.push(load_engine(a, card, k, (threads, 1), input)?);
        }
    }
    Ok(engines)
}

/// Times every engine `--rounds` times, interleaved, and Python onnxruntime after each
/// round when asked (returned as an engine of its own).
fn time_rounds(
    a: &BenchExtractArgs,
    py: &std::path::Path,
    report: &ExtractReport,
    input: &[f32],
    engines: &mut [Engine],
) -> Result<Option<Engine>> {
    let b = a.batch;
    let mut python_engine: Option<Engine> = None;
    for round in 0..a.rounds {
        for e in engines.iter_mut() {
            let backbone = e.backbone.clone().expect("loaded");
            let t = Instant::now();
            let secs = time_streams(a.min_time, e.streams, || backbone.run(input, b).map(|_| ()))?;
            e.wall_s += t.elapsed().as_secs_f64();
            e.round_medians.push(stats(&secs).1);
            e.secs.extend(secs);
            eprintln!(
                "round {}: {} {:.2} ms/batch",
                round + 1,
                e.label,
                e.round_medians[round]
            );
        }
        if a.compare_onnxruntime {
            let run = python_onnxruntime(a, py, report, input)?;
            let pe = python_engine.get_or_insert_with(|| Engine {
                label: "python-onnxruntime".into(),
                version: run.version.clone(),
                kind: None,
                backbone: None,
                streams: 1,
                threads: report.threads,
                setup: (run.load_s, 0.0, run.warmup_ms),
                secs: Vec::new(),
                round_medians: Vec::new(),
                wall_s: 0.0,
                output: run.output.clone(),
            });
            pe.wall_s += run.secs.iter().sum::<f64>();
            pe.round_medians.push(stats(&run.secs).1);
            eprintln!(
                "round {}: python-onnxruntime {:.2} ms/batch",
                round + 1,
                pe.round_medians[round]
            );
            pe.secs.extend(run.secs);
        }
    }
    Ok(python_engine)
}

/// The report's rows: each engine's figures, its ratios to Python onnxruntime (single-run
/// engines) and the largest difference of its output from tract's single run.
fn compare(engines: &[Engine], batch: usize, gflops: Option<f64>) -> Vec<EngineRow> {
    let python = engines.iter().find(|e| e.kind.is_none());
    let python_median = python.map(|e| stats(&e.secs).1);
    let python_rounds = python.map(|e| e.round_medians.clone());
    let is_reference = |e: &Engine| e.kind == Some(RuntimeKind::Tract) && e.streams == 1;
    let tract_output = engines
        .iter()
        .find(|e| is_reference(e))
        .map(|e| e.output.clone());
    let mut rows = Vec::new();
    for e in engines {
        let mut r = row(e, batch, gflops);
        if e.kind.is_some() && e.streams == 1 {
            r.median_over_python = python_median.map(|m| r.ms_per_batch_median / m);
            r.round_ratio_over_python = python_rounds
                .as_ref()
                .and_then(|p| round_ratio(&e.round_medians, p));
        }
        if !is_reference(e) {
            r.max_abs_diff = tract_output.as_ref().map(|t| max_abs_diff(t, &e.output));
        }
        rows.push(r);
    }
    rows
}

fn print_table(r: &ExtractReport) -> std::io::Result<()> {
    let gf = r.gflops_per_image.map_or("?".into(), |g| format!("{g:.2}"));
    outln!(
        "{} ({}): input {}, output {}, {} threads, {gf} GFLOP/image, {} round(s)",
        r.name,
        r.model,
        shape_str(&r.input_shape),
        shape_str(&r.output_shape),
        r.threads,
        r.rounds
    )?;
    outln!("engine               thr load s  runs  ms/batch    median       min  ms/image images/s  GFLOP/s  ÷python ÷py/round  max|Δ| vs tract")?;
    for e in &r.rows {
        let gfs = e.gflops_per_s.map_or("-".into(), |g| format!("{g:.1}"));
        let vs = e
            .median_over_python
            .map_or("-".into(), |v| format!("{v:.2}"));
        let by_round = e
            .round_ratio_over_python
            .map_or("-".into(), |v| format!("{v:.2}"));
        let diff = e.max_abs_diff.map_or("-".into(), |d| format!("{d:.2e}"));
        outln!(
            "{:<20} {:>3} {:>6.2} {:>5} {:>9.2} {:>9.2} {:>9.2} {:>9.2} {:>8.2} {:>8} {:>8} {:>9} {:>8}",
            e.engine,
            e.threads,
            e.load_s,
            e.runs,
            e.ms_per_batch,
            e.ms_per_batch_median,
            e.ms_per_batch_min,
            e.ms_per_image,
            e.images_per_s,
            gfs,
            vs,
            by_round,
            diff
        )?;
    }
    outln!(
        "max |output| {:.3}; ÷python: median ms over Python onnxruntime's (< 1: faster); \
         ÷py/round: the median over rounds of the same ratio within each round",
        r.max_abs_output
    )?;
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

    #[test]
    fn round_ratio_is_the_median_of_same_round_ratios() {
        // A drift that slows both engines in round 2 cancels within the round.
        assert_eq!(
            round_ratio(&[10.0, 20.0, 11.0], &[10.0, 20.0, 10.0]),
            Some(1.0)
        );
        assert_eq!(round_ratio(&[12.0, 9.0], &[10.0, 10.0]), Some(1.05));
        assert_eq!(round_ratio(&[], &[]), None);
    }
}
