//! What `vgloc bench extract`, its engines and its Python side share: the arguments, the
//! report they fill, and the shape of an output.

use crate::model::BackboneOutput;
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;

/// `vgloc bench extract`'s own arguments (intra-op threads: the global `--threads`); the
/// preprocessing and `--runtime` flags it shares with other commands are the CLI's, which
/// resolves them into the model card and runtime choice [`super::run`] takes.
#[derive(Debug, Clone, Args)]
pub struct BenchExtractArgs {
    /// The ONNX model (its sidecar `M.json` gives the input size unless `--resize`).
    #[arg(long)]
    pub model: PathBuf,
    /// Images per run.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Repeat runs until at least this many seconds were timed (per engine and round).
    #[arg(long, default_value_t = 2.0)]
    pub min_time: f64,
    /// Rounds: each times every engine once, in turn.
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// Seed of the synthetic input batch.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also time each runtime's throughput layout: `--threads` single-threaded runs at once.
    #[arg(long)]
    pub parallel: bool,
    /// Also run the model with Python onnxruntime and print the ratios and the output difference.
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
    /// `tract`, `onnxruntime` (vgloc's), `python-onnxruntime`; `×S` for S parallel runs.
    pub engine: String,
    /// Engine version, when known.
    pub version: Option<String>,
    /// Runs at once (1, or `--threads` with `--parallel`).
    pub streams: usize,
    /// Intra-op threads of each run.
    pub threads: usize,
    /// Seconds to load the model (for tract this includes the checks and the 1-image plan,
    /// for onnxruntime the session's graph optimisation); the first round's.
    pub load_s: f64,
    /// Seconds to prepare this batch size after loading (0 when already done).
    pub compile_s: f64,
    /// The untimed first run, milliseconds.
    pub warmup_ms: f64,
    /// Timed runs (all rounds).
    pub runs: usize,
    /// Mean milliseconds per run of one batch.
    pub ms_per_batch: f64,
    /// Median milliseconds per run (robust to a busy machine).
    pub ms_per_batch_median: f64,
    /// Fastest run, milliseconds.
    pub ms_per_batch_min: f64,
    /// `ms_per_batch / batch`.
    pub ms_per_image: f64,
    /// Images per second: `1000 / ms_per_image` for one stream; images ÷ wall time for
    /// parallel streams.
    pub images_per_s: f64,
    /// Counted FLOPs per second, in GFLOP/s, when the model's FLOPs are known.
    pub gflops_per_s: Option<f64>,
    /// This row's median ÷ Python onnxruntime's median (< 1: faster), when compared (single
    /// streams only: the same threads on the same input).
    pub median_over_python: Option<f64>,
    /// The median over rounds of this row's round median ÷ Python's in the same round: what
    /// a machine whose speed drifts between minutes cannot move (single streams only).
    pub round_ratio_over_python: Option<f64>,
    /// Largest |this − tract| over all output values (`null` for single-stream tract, the
    /// reference, or when tract was not run).
    pub max_abs_diff: Option<f64>,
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
    /// Output tensor shape for the whole batch.
    pub output_shape: Vec<usize>,
    /// Intra-op threads of the single-stream engines (`--threads`).
    pub threads: usize,
    /// Images per run.
    pub batch: usize,
    /// `--min-time`.
    pub min_time_s: f64,
    /// `--rounds`.
    pub rounds: usize,
    /// GFLOPs of one image at this input size (2 per multiply-add of Conv/MatMul/Gemm).
    pub gflops_per_image: Option<f64>,
    /// The engines, in the order they ran in each round.
    pub rows: Vec<EngineRow>,
    /// Largest |value| of the first engine's output, for scale.
    pub max_abs_output: f64,
}

/// The batch's outputs as one tensor: its shape and row-major values.
pub(super) fn flatten(outs: &[BackboneOutput]) -> (Vec<usize>, Vec<f32>) {
    // One row per output: per image, or per clip of a whole-clip model.
    let mut shape = vec![outs.len()];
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

pub(super) fn shape_str(s: &[usize]) -> String {
    s.iter()
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("×")
}
