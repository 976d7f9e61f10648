//! Service configuration: a TOML file (`config/default.toml` documents every key), then
//! `VGLOC_*` environment variables, then command-line flags, each overriding the one before.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

pub use super::limits_config::Limits;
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
    pub ui: super::ui::UiConfig,
    /// Connection timeouts and bound.
    pub connections: super::connections::Connections,
}

/// `nprobe` (IVF, IMI) and `ef_search` (HNSW) of the served database; a request may set
/// its own (`/localize?nprobe=N&ef_search=N`) up to the maxima, which bound its CPU time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Search {
    /// Inverted lists visited per query when the request names none.
    pub nprobe: usize,
    /// HNSW candidate list size when the request names none.
    pub ef_search: usize,
    /// Largest `nprobe` a request may ask for.
    pub max_nprobe: usize,
    /// Largest `ef_search` a request may ask for.
    pub max_ef_search: usize,
}

impl Default for Search {
    fn default() -> Self {
        let p = crate::index::SearchParams::default();
        Search {
            nprobe: p.nprobe,
            ef_search: p.ef_search,
            max_nprobe: 4096,
            max_ef_search: 4096,
        }
    }
}

/// Settings of the admin endpoints, which change the loaded database.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Admin {
    /// File holding the bearer token (surrounding whitespace is trimmed). Without a token
    /// (here or `VGLOC_ADMIN_TOKEN`) the admin endpoints answer 403.
    pub token_file: Option<PathBuf>,
    /// Where `POST /v1/snapshot` writes the database (default: the file it was loaded from).
    pub snapshot_path: Option<PathBuf>,
    /// The token itself: from `VGLOC_ADMIN_TOKEN`, or read from `token_file` when the
    /// server binds. Never read from the TOML file, never serialized, never logged.
    #[serde(skip)]
    pub token: Option<Secret>,
}

/// A string kept out of `Debug` output and serialization.
#[derive(Clone, PartialEq, Eq)]
pub struct Secret(String);

impl Secret {
    /// Wraps `s`.
    pub fn new(s: impl Into<String>) -> Self {
        Secret(s.into())
    }

    /// The secret's bytes.
    pub fn expose(&self) -> &[u8] {
        self.0.as_bytes()
    }
}

impl std::fmt::Debug for Secret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Secret(<redacted>)")
    }
}

impl Admin {
    /// Fills [`Admin::token`] from `token_file` unless a token is already set
    /// (`VGLOC_ADMIN_TOKEN` wins over the file). An unreadable or empty file is an error.
    pub fn resolve_token(&mut self) -> Result<()> {
        if self.token.is_none() {
            if let Some(f) = &self.token_file {
                let text = std::fs::read_to_string(f).with_context(|| {
                    format!("admin.token_file: reading the token from {}", f.display())
                })?;
                if text.trim().is_empty() {
                    bail!("admin.token_file {} is empty", f.display());
                }
                check_private(f)?;
                self.token = Some(Secret::new(text.trim()));
            }
        }
        if self.token.as_ref().is_some_and(|t| t.0.is_empty()) {
            bail!("VGLOC_ADMIN_TOKEN is empty; unset it to disable the admin endpoints");
        }
        Ok(())
    }
}

/// Refuses a token file that users other than its owner may read or change.
fn check_private(f: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(f)?.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            bail!(
                "admin.token_file {} is open to other users (mode {mode:03o}); make it private: \
                 chmod 600 {}",
                f.display(),
                f.display()
            );
        }
    }
    Ok(())
}

/// Log format on stderr.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// One readable line per event.
    #[default]
    Human,
    /// One JSON object per event.
    Json,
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

/// Values given on the command line; `None` keeps the file's or environment's value.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    /// `--db`.
    pub db: Option<PathBuf>,
    /// `--model`.
    pub model: Option<PathBuf>,
    /// `--bind`.
    pub bind: Option<String>,
    /// `--runtime`.
    pub runtime: Option<RuntimeChoice>,
}

/// Parses variable `name` (when `env` has it) into `slot`; the error names the variable.
pub(super) fn env_value<T: std::str::FromStr>(
    env: &dyn Fn(&str) -> Option<String>,
    name: &str,
    slot: &mut T,
) -> Result<()>
where
    T::Err: std::fmt::Display,
{
    if let Some(v) = env(name) {
        *slot = v
            .trim()
            .parse()
            .map_err(|e| anyhow::anyhow!("environment variable {name}={v:?}: {e}"))?;
    }
    Ok(())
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

    /// Applies `VGLOC_*` variables looked up with `env` (a function, so tests need not
    /// touch the process environment).
    pub fn apply_env(&mut self, env: &dyn Fn(&str) -> Option<String>) -> Result<()> {
        if let Some(v) = env("VGLOC_BIND") {
            self.bind = v;
        }
        if let Some(v) = env("VGLOC_DB") {
            self.db = Some(v.into());
        }
        if let Some(v) = env("VGLOC_MODEL") {
            self.model = Some(v.into());
        }
        if let Some(v) = env("VGLOC_RUNTIME") {
            self.runtime = v
                .parse()
                .map_err(|e| anyhow::anyhow!("environment variable VGLOC_RUNTIME={v:?}: {e}"))?;
        }
        self.limits.apply_env(env)?;
        let q = &mut self.search;
        env_value(env, "VGLOC_NPROBE", &mut q.nprobe)?;
        env_value(env, "VGLOC_EF_SEARCH", &mut q.ef_search)?;
        env_value(env, "VGLOC_MAX_NPROBE", &mut q.max_nprobe)?;
        env_value(env, "VGLOC_MAX_EF_SEARCH", &mut q.max_ef_search)?;
        env_value(env, "VGLOC_UI_SERVE_IMAGES", &mut self.ui.serve_images)?;
        if let Some(v) = env("VGLOC_UI_TILE_URL") {
            self.ui.tile_url = Some(v).filter(|v| !v.is_empty());
        }
        if let Some(v) = env("VGLOC_UI_TILE_ATTRIBUTION") {
            self.ui.tile_attribution = Some(v);
        }
        self.connections.apply_env(env)?;
        if let Some(v) = env("VGLOC_LOG_FORMAT") {
            self.logging.format = match v.trim() {
                "human" => LogFormat::Human,
                "json" => LogFormat::Json,
                other => {
                    bail!("environment variable VGLOC_LOG_FORMAT={other:?}: expected human or json")
                }
            };
        }
        if let Some(v) = env("VGLOC_LOG") {
            self.logging.level = v;
        }
        if let Some(v) = env("VGLOC_ADMIN_TOKEN_FILE") {
            self.admin.token_file = Some(v.into());
        }
        if let Some(v) = env("VGLOC_ADMIN_TOKEN") {
            self.admin.token = Some(Secret::new(v.trim()));
        }
        if let Some(v) = env("VGLOC_SNAPSHOT_PATH") {
            self.admin.snapshot_path = Some(v.into());
        }
        Ok(())
    }

    /// Applies command-line flags.
    pub fn apply_overrides(&mut self, o: &Overrides) {
        if let Some(v) = &o.bind {
            self.bind = v.clone();
        }
        if let Some(v) = &o.db {
            self.db = Some(v.clone());
        }
        if let Some(v) = &o.model {
            self.model = Some(v.clone());
        }
        if let Some(v) = o.runtime {
            self.runtime = v;
        }
    }

    /// File (named, or [`DEFAULT_CONFIG_PATH`] when it exists, else built-in defaults),
    /// then environment, then flags; validated.
    pub fn resolve(
        file: Option<&Path>,
        env: &dyn Fn(&str) -> Option<String>,
        overrides: &Overrides,
    ) -> Result<Self> {
        let named = file
            .map(Path::to_path_buf)
            .or_else(|| env("VGLOC_CONFIG").map(PathBuf::from));
        let mut cfg = match named {
            Some(p) => Self::from_file(&p)?,
            None if Path::new(DEFAULT_CONFIG_PATH).is_file() => {
                Self::from_file(Path::new(DEFAULT_CONFIG_PATH))?
            }
            None => Self::default(),
        };
        cfg.apply_env(env)?;
        cfg.apply_overrides(overrides);
        cfg.validate()?;
        Ok(cfg)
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

#[cfg(test)]
#[path = "config_tests.rs"]
mod tests;
