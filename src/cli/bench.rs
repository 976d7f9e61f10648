//! `vgloc bench ...`: the subcommands' flags, handed to the harness in [`crate::bench`]. The
//! flags each benchmark alone takes are declared beside the code that reads them (one list,
//! not a copy here); the groups shared with other commands (preprocessing, `--runtime`, the
//! aggregator, the sequence units) are the CLI's and are resolved here.

use super::args::{AggregatorArgs, PreprocessArgs};
use super::runtime::RuntimeArgs;
use super::train::SeqTrainArgs;
use crate::bench;
use anyhow::Result;
use clap::{Args, Subcommand};

/// `vgloc bench` subcommands.
#[derive(Debug, Subcommand)]
#[allow(clippy::large_enum_variant)] // parsed once per process: boxing would buy nothing
pub enum BenchCommand {
    /// Index types on .npy descriptors: QPS, recall of the exact top-k, build time, memory.
    Index(bench::index::BenchIndexArgs),
    /// Backbone speed: ms/batch, ms/image, images/s of an ONNX model (optionally vs onnxruntime).
    Extract(BenchExtractArgs),
    /// A grid (TOML) of models × aggregators × PCA × test methods × datasets → JSON, CSV, Markdown.
    Run(bench::run::BenchRunArgs),
    /// The same descriptors in RAM and in Milvus, same spec: import, recall, QPS, p50/p99.
    Store(bench::store::BenchStoreArgs),
    /// The training engine: seconds per optimiser step and per described map on a model's cut.
    Train(BenchTrainArgs),
    /// Recall vs matching time (memory as labels) from `bench index --json` reports, as SVG.
    Plot(bench::plot::BenchPlotArgs),
}

/// `vgloc bench extract` arguments: the harness's own and the shared groups.
#[derive(Debug, Clone, Args)]
pub struct BenchExtractArgs {
    #[command(flatten)]
    own: bench::extract::BenchExtractArgs,
    /// Preprocessing overrides (only the input size matters for timing).
    #[command(flatten)]
    pre: PreprocessArgs,
    /// Which vgloc runtimes to time: tract, onnxruntime, or auto (tract, and onnxruntime
    /// when its library is found).
    #[command(flatten)]
    runtime: RuntimeArgs,
}

/// `vgloc bench train` arguments: the harness's own and the groups shared with `vgloc train`.
#[derive(Debug, Clone, Args)]
pub struct BenchTrainArgs {
    #[command(flatten)]
    own: bench::train::BenchTrainArgs,
    #[command(flatten)]
    preprocess: PreprocessArgs,
    #[command(flatten)]
    aggregator: AggregatorArgs,
    /// Sequence units (`--seq-len F`, the sequence aggregator and its layer), as `vgloc
    /// train`.
    #[command(flatten)]
    seq: SeqTrainArgs,
}

/// Runs a `vgloc bench` command.
pub fn run(c: BenchCommand) -> Result<()> {
    match c {
        BenchCommand::Index(a) => bench::index::run_index(a).map(|_| ()),
        BenchCommand::Run(a) => bench::run::run(a),
        BenchCommand::Extract(BenchExtractArgs { own, pre, runtime }) => {
            let model = own.model.clone();
            let card = move || pre.card_for(&model);
            let runtime = move || Ok(runtime.given()?.unwrap_or_default());
            bench::extract::run(own, card, runtime).map(|_| ())
        }
        BenchCommand::Store(a) => bench::store::run(a),
        BenchCommand::Plot(a) => bench::plot::run(a),
        BenchCommand::Train(BenchTrainArgs {
            own,
            preprocess,
            aggregator,
            seq,
        }) => {
            let model = own.model.clone();
            let seed = aggregator.seed;
            let shared = bench::train::Shared {
                card: Box::new(move || preprocess.card_for(&model)),
                head: Box::new(move || aggregator.spec()),
                seed,
                seq: Box::new(move || seq.training()),
            };
            bench::train::run(own, shared)
        }
    }
}
