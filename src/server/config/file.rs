//! The file layer of the configuration: [`ServerConfig`], what a TOML file may hold
//! (`config/default.toml` documents every key) with the built-in defaults, and the checks
//! run once every layer is applied.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use super::admin::Admin;
use super::connections::Connections;
use super::limits::Limits;
use super::search::Search;
use super::ui::UiConfig;
use crate::model::runtime::{RuntimeChoice, RuntimeOptions, Threads};

/// The configuration file read when none is named and it exists.
pub const DEFAULT_CONFIG_PATH: &str = "config/default.toml";

/// Everything `vgloc serve` needs to start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Address to listen on (`127.0.0.1:0` picks a free port).
    pub bind: String,
    /// Descriptor database written by `vgloc index` (required).
    pub db: Option<PathBuf>,
    /// ONNX model to use instead of the path recorded in the database (same SHA-256).
    pub model: Option<PathBuf>,
    /// Backbone runtime: `tract`, `onnxruntime` or `auto` (onnxruntime when its library is
    /// found). Its threads follow `limits.max_concurrent` and `--threads`.
    pub runtime: RuntimeChoice,
    /// Request limits and backpressure.
    pub limits: Limits,
    /// Log output.
    pub logging: Logging,
    /// The authenticated endpoints (`POST /v1/images`, `POST /v1/snapshot`).
    pub admin: Admin,
    /// Search knobs of approximate indexes: defaults and the most a request may ask for.
    pub search: Search,
    /// The web page: map tiles and whether database images are served.
    pub ui: UiConfig,
    /// Connection timeouts and bound.
    pub connections: Connections,
}

named_enum! {
    /// Log format on stderr.
    #[derive(Default)]
    LogFormat("log format") {
        /// One readable line per event.
        #[default]
        Human = "human",
        /// One JSON object per event.
        Json = "json",
    }
}

/// Logging settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Logging {
    /// `human` or `json`.
    pub format: LogFormat,
    /// A tracing filter such as `info` or `vgloc=debug,info` (`VGLOC_LOG` overrides it).
    pub level: String,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            bind: "127.0.0.1:8080".into(),
            db: None,
            model: None,
            runtime: RuntimeChoice::Auto,
            limits: Limits::default(),
            logging: Logging::default(),
            admin: Admin::default(),
            search: Search::default(),
            ui: Default::default(),
            connections: Default::default(),
        }
    }
}

impl Default for Logging {
    fn default() -> Self {
        Logging {
            format: LogFormat::Human,
            level: "info".into(),
        }
    }
}

impl ServerConfig {
    /// Parses TOML text; unknown keys are errors (a typo must not silently keep a default).
    pub fn from_toml(text: &str) -> Result<Self> {
        Ok(toml::from_str(text)?)
    }

    /// Reads a TOML file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading configuration {}", path.display()))?;
        Self::from_toml(&text).with_context(|| format!("configuration {}", path.display()))
    }

    /// The backbone runtime on `cores` cores (0: all): `limits.max_concurrent` extractions
    /// at once share the cores, a lone request gets all of them.
    pub fn runtime_options(&self, cores: usize) -> RuntimeOptions {
        RuntimeOptions {
            choice: self.runtime,
            threads: Threads::server(cores, self.limits.concurrency()),
        }
    }

    /// The listen address, parsed.
    pub fn bind_addr(&self) -> Result<SocketAddr> {
        self.bind.parse().with_context(|| {
            format!(
                "bind = {:?} is not an address such as 127.0.0.1:8080",
                self.bind
            )
        })
    }

    /// Checks ranges and required keys; the error names the key.
    pub fn validate(&self) -> Result<()> {
        self.bind_addr()?;
        if self.db.is_none() {
            bail!("no database: set db in the configuration, VGLOC_DB or --db");
        }
        self.limits.validate()?;
        self.ui.validate()?;
        self.connections.validate()?;
        let q = &self.search;
        for (key, v, max, max_key) in [
            ("nprobe", q.nprobe, q.max_nprobe, "max_nprobe"),
            ("ef_search", q.ef_search, q.max_ef_search, "max_ef_search"),
        ] {
            if max == 0 || max > 1 << 20 {
                bail!("search.{max_key} must be between 1 and 1048576 (got {max})");
            }
            if v == 0 || v > max {
                bail!("search.{key} must be between 1 and search.{max_key} = {max} (got {v})");
            }
        }
        Ok(())
    }
}
