//! The environment layer of the configuration: every `VGLOC_*` variable, applied over the
//! file's values, section by section. The variables are looked up through a function (the
//! process environment in `vgloc serve`, a map in tests); nothing else reads them.

use super::admin::Secret;
use super::connections::Connections;
use super::file::{LogFormat, ServerConfig};
use super::limits::Limits;
use anyhow::{bail, Result};
use std::path::PathBuf;

/// Parses variable `name` (when `env` has it) into `slot`; the error names the variable.
fn env_value<T: std::str::FromStr>(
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

/// `VGLOC_CONFIG`: the configuration file, when no `--config` names one.
pub(super) fn config_file(env: &dyn Fn(&str) -> Option<String>) -> Option<PathBuf> {
    env("VGLOC_CONFIG").map(PathBuf::from)
}

impl ServerConfig {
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
}

impl Limits {
    /// Applies the `VGLOC_*` variables of this section looked up with `env`.
    pub fn apply_env(&mut self, env: &dyn Fn(&str) -> Option<String>) -> Result<()> {
        env_value(env, "VGLOC_MAX_BODY_BYTES", &mut self.max_body_bytes)?;
        env_value(env, "VGLOC_MAX_IMAGE_PIXELS", &mut self.max_image_pixels)?;
        env_value(env, "VGLOC_MAX_JPEG_SCANS", &mut self.max_jpeg_scans)?;
        env_value(
            env,
            "VGLOC_MAX_REQUEST_PIXELS",
            &mut self.max_request_pixels,
        )?;
        env_value(
            env,
            "VGLOC_MAX_INFLIGHT_PIXELS",
            &mut self.max_inflight_pixels,
        )?;
        env_value(
            env,
            "VGLOC_REQUEST_TIMEOUT_MS",
            &mut self.request_timeout_ms,
        )?;
        env_value(env, "VGLOC_MAX_CONCURRENT", &mut self.max_concurrent)?;
        env_value(env, "VGLOC_QUEUE", &mut self.queue)?;
        env_value(env, "VGLOC_DEFAULT_K", &mut self.default_k)?;
        env_value(env, "VGLOC_MAX_K", &mut self.max_k)?;
        env_value(env, "VGLOC_MAX_SEQ_FRAMES", &mut self.max_seq_frames)?;
        Ok(())
    }
}

impl Connections {
    /// Reads `VGLOC_HEADER_READ_TIMEOUT_MS`, `VGLOC_IDLE_TIMEOUT_MS` and
    /// `VGLOC_MAX_CONNECTIONS` through `env`.
    pub fn apply_env(&mut self, env: &dyn Fn(&str) -> Option<String>) -> Result<()> {
        for (name, slot) in [
            (
                "VGLOC_HEADER_READ_TIMEOUT_MS",
                &mut self.header_read_timeout_ms,
            ),
            ("VGLOC_IDLE_TIMEOUT_MS", &mut self.idle_timeout_ms),
        ] {
            if let Some(v) = env(name) {
                *slot = v
                    .trim()
                    .parse()
                    .map_err(|e| anyhow::anyhow!("environment variable {name}={v:?}: {e}"))?;
            }
        }
        if let Some(v) = env("VGLOC_MAX_CONNECTIONS") {
            self.max_connections = v.trim().parse().map_err(|e| {
                anyhow::anyhow!("environment variable VGLOC_MAX_CONNECTIONS={v:?}: {e}")
            })?;
        }
        Ok(())
    }
}
