//! The engines `vgloc bench extract` times: loading each vgloc runtime, and the timing
//! loops (one stream, or several at once).

use super::shared::{flatten, BenchExtractArgs};
use crate::model::runtime::{library, RuntimeChoice, RuntimeKind, RuntimeOptions, Threads};
use crate::model::{Backbone, ModelCard};
use anyhow::Result;
use std::sync::Arc;
use std::time::Instant;

/// An engine being timed.
pub(super) struct Engine {
    pub label: String,
    pub version: Option<String>,
    pub kind: Option<RuntimeKind>,
    pub backbone: Option<Arc<dyn Backbone>>,
    pub streams: usize,
    pub threads: usize,
    pub setup: (f64, f64, f64),
    pub secs: Vec<f64>,
    /// Median milliseconds of each round, in order.
    pub round_medians: Vec<f64>,
    pub wall_s: f64,
    pub output: Vec<f32>,
}

/// The vgloc runtimes `--runtime` asks to time.
pub(super) fn runtimes(choice: RuntimeChoice) -> Vec<RuntimeKind> {
    match choice {
        RuntimeChoice::Tract => vec![RuntimeKind::Tract],
        RuntimeChoice::Onnxruntime => vec![RuntimeKind::Onnxruntime],
        RuntimeChoice::Auto => match library::open() {
            Ok(_) => vec![RuntimeKind::Tract, RuntimeKind::Onnxruntime],
            Err(e) => {
                eprintln!("note: using tract only, onnxruntime cannot be timed: {e}");
                vec![RuntimeKind::Tract]
            }
        },
    }
}

/// Loads `card`'s model on `kind` with `threads` per run and runs it once.
pub(super) fn load_engine(
    a: &BenchExtractArgs,
    card: &ModelCard,
    kind: RuntimeKind,
    (streams, threads): (usize, usize),
    input: &[f32],
) -> Result<Engine> {
    let choice = match kind {
        RuntimeKind::Tract => RuntimeChoice::Tract,
        RuntimeKind::Onnxruntime => RuntimeChoice::Onnxruntime,
    };
    let opts = RuntimeOptions {
        choice,
        threads: Threads::fixed(threads),
    };
    let b = a.batch;
    // Set-up, not per-image time: parse + checks + plan(s), then one untimed run.
    let t = Instant::now();
    let backbone = crate::model::runtime::load(&a.model, card.clone(), &opts)?;
    let load_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    backbone.warm_up(b)?;
    let compile_s = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let first = backbone.run(input, b)?;
    let warmup_ms = t.elapsed().as_secs_f64() * 1e3;
    let version = match kind {
        RuntimeKind::Tract => "tract-onnx 0.23".to_string(),
        RuntimeKind::Onnxruntime => format!("onnxruntime {}", library::open()?.version),
    };
    let label = if streams > 1 {
        format!("{}×{streams}", kind.name())
    } else {
        kind.name().to_string()
    };
    Ok(Engine {
        label,
        version: Some(version),
        kind: Some(kind),
        backbone: Some(backbone),
        streams,
        threads,
        setup: (load_s, compile_s, warmup_ms),
        secs: Vec::new(),
        round_medians: Vec::new(),
        wall_s: 0.0,
        output: flatten(&first).1,
    })
}

pub(super) fn max_abs_diff(a: &[f32], b: &[f32]) -> f64 {
    if a.len() != b.len() {
        return f64::INFINITY;
    }
    a.iter()
        .zip(b)
        .fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64))
}

/// Runs `f` on `streams` threads at once until `min_time` seconds have passed (each at
/// least once); the seconds of every run.
pub(super) fn time_streams(
    min_time: f64,
    streams: usize,
    f: impl Fn() -> Result<()> + Sync,
) -> Result<Vec<f64>> {
    if streams <= 1 {
        return time_runs(min_time, f);
    }
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..streams)
            .map(|_| s.spawn(|| time_runs(min_time, &f)))
            .collect();
        let mut all = Vec::new();
        for h in handles {
            all.extend(
                h.join()
                    .map_err(|_| anyhow::anyhow!("a timing thread panicked"))??,
            );
        }
        Ok(all)
    })
}

/// Runs `f` until `min_time` seconds have passed (at least once); seconds of each run.
fn time_runs(min_time: f64, f: impl Fn() -> Result<()>) -> Result<Vec<f64>> {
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
