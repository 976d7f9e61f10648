//! The backbone runtime on the command line: the `--runtime` flag group every command that
//! runs a backbone flattens, and `vgloc runtime install|info`.

use crate::model::runtime::library::{self, Installable};
use crate::model::runtime::{RuntimeChoice, RuntimeOptions, Threads};
use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use std::path::PathBuf;

/// The variable that sets the runtime when `--runtime` is not given.
pub const RUNTIME_ENV: &str = "VGLOC_RUNTIME";

/// `--runtime`, shared by every command that runs a backbone.
#[derive(Debug, Clone, Args, Default)]
pub struct RuntimeArgs {
    /// Backbone runtime: tract (built in), onnxruntime (its library: `vgloc runtime install
    /// onnxruntime` or VGLOC_ORT_LIB) or auto (onnxruntime when its library is found, else
    /// tract) [default: VGLOC_RUNTIME, else auto].
    #[arg(long, value_name = "RUNTIME", value_enum)]
    pub runtime: Option<RuntimeChoice>,
}

impl RuntimeArgs {
    /// The flag, else `VGLOC_RUNTIME`, else `None`.
    pub fn given(&self) -> Result<Option<RuntimeChoice>> {
        if let Some(r) = self.runtime {
            return Ok(Some(r));
        }
        match std::env::var(RUNTIME_ENV) {
            Ok(v) if !v.trim().is_empty() => v
                .parse()
                .map(Some)
                .with_context(|| format!("environment variable {RUNTIME_ENV}={v:?}")),
            _ => Ok(None),
        }
    }

    /// The runtime for extraction over many images: one thread per run, as many runs in
    /// parallel as `--threads` (the throughput layout).
    pub fn batch(&self) -> Result<RuntimeOptions> {
        Ok(RuntimeOptions {
            choice: self.given()?.unwrap_or_default(),
            threads: Threads::fixed(1),
        })
    }
}

/// `vgloc runtime ...`.
#[derive(Debug, Subcommand)]
pub enum RuntimeCommand {
    /// Fetch a runtime library into the vgloc cache (onnxruntime: the PyPI wheel's library).
    Install(InstallArgs),
    /// Say which runtime `auto` picks and where its library is.
    Info,
}

/// `vgloc runtime install` arguments.
#[derive(Debug, Args)]
pub struct InstallArgs {
    /// The runtime to install.
    #[arg(value_enum)]
    pub runtime: Installable,
    /// onnxruntime version (the PyPI `onnxruntime` wheel).
    #[arg(long, default_value = library::DEFAULT_VERSION)]
    pub version: String,
    /// Python whose pip downloads the wheel.
    #[arg(long, default_value = "python3")]
    pub python: PathBuf,
}

/// Runs `vgloc runtime ...`.
pub fn run(c: RuntimeCommand) -> Result<()> {
    match c {
        RuntimeCommand::Install(a) => {
            // The only one: another would need its own installer here.
            let Installable::Onnxruntime = a.runtime;
            let path = library::install(&a.python, Some(&a.version))?;
            // Opened once here so that a library this machine cannot run fails now.
            std::env::set_var("VGLOC_ORT_LIB", &path);
            let lib = library::open()?;
            eprintln!(
                "installed onnxruntime {} at {}; `--runtime auto` (the default) now uses it",
                lib.version,
                path.display()
            );
            outln!("{}", path.display())?;
        }
        RuntimeCommand::Info => match library::open() {
            Ok(lib) => outln!("auto: onnxruntime {} ({})", lib.version, lib.path.display())?,
            Err(e) => outln!("auto: tract ({e})")?,
        },
    }
    Ok(())
}
