//! The `vgloc` command line. Each subcommand has its own argument struct and file; shared
//! groups of flags (model preprocessing, extraction) are flattened structs, not a global bag.

mod args;
mod bench;
mod check;
mod db;
mod demo;
mod eval;
mod index;
pub mod models;
pub mod models_cost;
mod push;
mod runtime;
mod seq;
mod serve;
mod synth;
mod train;

use crate::server::config::LogFormat;
use anyhow::Result;
use clap::{Parser, Subcommand};

/// Visual geo-localization: build descriptor databases of geotagged images and find where
/// photos were taken.
#[derive(Debug, Parser)]
#[command(name = "vgloc", version, about)]
pub struct Cli {
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Human)]
    pub log_format: LogFormat,
    /// Cores for the backbone and search (0: all): extraction runs this many images at a
    /// time, a lone server request or `bench extract` this many intra-op threads.
    #[arg(long, global = true, default_value_t = 0)]
    pub threads: usize,
    /// The command.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Generate the synthetic city (a geotagged street dataset).
    Synth(synth::SynthArgs),
    /// Describe database images with a model and write a descriptor database.
    Index(index::IndexArgs),
    /// Train an aggregation head (NetVLAD, GeM(+FC), CRN, RRM) with the triplet loss, on a frozen
    /// backbone or fine-tuning its last stage.
    Train(train::TrainArgs),
    /// Measure Recall@N of a query folder against a database.
    Eval(eval::EvalArgs),
    /// Run the whole pipeline on the synthetic city and print the results.
    Demo(demo::DemoArgs),
    /// Import, build and inspect backbone models.
    #[command(subcommand)]
    Models(models::ModelsCommand),
    /// Run the HTTP retrieval service: POST /localize answers ranked geotagged candidates.
    Serve(serve::ServeArgs),
    /// Add images to a database without rebuilding it (Flat, IVF, PQ, IVFPQ, IMI, HNSW).
    Add(db::AddArgs),
    /// Export database (and query) descriptors as .npy plus a metadata CSV.
    Export(db::ExportArgs),
    /// List a database's rows whose geotags no database should hold; --out writes a copy
    /// without them.
    Check(check::CheckArgs),
    /// Copy a database file into a Milvus collection (milvus://HOST:PORT/COLLECTION).
    Push(push::PushArgs),
    /// Benchmarks: `bench index` measures index types (optionally against FAISS).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Backbone runtimes: `runtime install onnxruntime` fetches the faster one.
    #[command(subcommand)]
    Runtime(runtime::RuntimeCommand),
}

fn init_logging(format: LogFormat) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("VGLOC_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = if format == LogFormat::Json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

/// Parses the process arguments and runs the command.
pub fn main() -> Result<()> {
    let cli = Cli::parse();
    init_logging(cli.log_format);
    crate::model::runtime::tract::init_threads(cli.threads);
    if cli.threads > 0 {
        // Also size rayon's pool (decoding, aggregation, search); ignore if already built.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(cli.threads)
            .build_global();
    }
    match cli.command {
        Command::Synth(a) => synth::run(a),
        Command::Index(a) => index::run(a).map(|_| ()),
        Command::Train(a) => train::run(a),
        Command::Eval(a) if seq::is_seq_eval(&a) => seq::run_eval(a),
        Command::Eval(a) if crate::index::is_milvus(a.db_path()) => eval::run_on_engine(a),
        Command::Eval(a) => eval::run(a).map(|_| ()),
        Command::Demo(a) => demo::run(a),
        Command::Models(c) => models::run(c),
        Command::Serve(a) => serve::run(a),
        Command::Add(a) if crate::index::is_milvus(&a.db) => push::run_add_remote(a),
        Command::Add(a) => db::run_add(a).map(|_| ()),
        Command::Push(a) => push::run_push(a),
        Command::Export(a) => db::run_export(a),
        Command::Check(a) => check::run(a),
        Command::Bench(c) => bench::run(c),
        Command::Runtime(c) => runtime::run(c),
    }
}
