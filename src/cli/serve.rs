//! `vgloc serve`: the HTTP retrieval service (see [`crate::server`]).

use crate::server::config::{LogFormat, Overrides, ServerConfig};
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

/// `vgloc serve` arguments; each flag overrides `VGLOC_*` variables and the TOML file.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// TOML configuration (default: VGLOC_CONFIG, else config/default.toml when it exists,
    /// else built-in defaults).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Descriptor database written by `vgloc index` (VGLOC_DB).
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// ONNX model, when it is no longer at the path recorded in the database (VGLOC_MODEL).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Listen address such as 127.0.0.1:8080; port 0 picks a free one (VGLOC_BIND).
    #[arg(long)]
    pub bind: Option<String>,
    /// The backbone runtime (`runtime` in the configuration, VGLOC_RUNTIME).
    #[command(flatten)]
    pub runtime: super::runtime::RuntimeArgs,
}

/// The subscriber for `logging` of the configuration, unless `--log-format` was given on
/// the command line: `cli::main` has already installed that one globally.
fn log_dispatch(cfg: &ServerConfig) -> Option<tracing::Dispatch> {
    let explicit = std::env::args().any(|a| a == "--log-format" || a.starts_with("--log-format="));
    if explicit {
        return None;
    }
    let filter = tracing_subscriber::EnvFilter::try_new(&cfg.logging.level)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let b = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    Some(match cfg.logging.format {
        LogFormat::Json => tracing::Dispatch::new(b.json().finish()),
        LogFormat::Human => tracing::Dispatch::new(b.finish()),
    })
}

/// Runs `vgloc serve` until SIGINT or SIGTERM.
pub fn run(a: ServeArgs) -> Result<()> {
    let env = |k: &str| std::env::var(k).ok();
    let overrides = Overrides {
        db: a.db,
        model: a.model,
        bind: a.bind,
        runtime: a.runtime.runtime,
    };
    let cfg = ServerConfig::resolve(a.config.as_deref(), &env, &overrides)?;
    let log = log_dispatch(&cfg);
    crate::server::run(cfg, log)
}
