//! Service configuration in layers: a TOML file ([`file`](mod@file);
//! `config/default.toml` documents every key), then `VGLOC_*` environment variables
//! ([`env`](mod@env)), then command-line flags ([`flags`]), each overriding the one before;
//! [`ServerConfig::resolve`] applies them in that order. One file per section: [`limits`],
//! [`connections`], [`search`], [`ui`], [`admin`].

pub mod admin;
pub mod connections;
pub mod env;
pub mod file;
pub mod flags;
pub mod limits;
pub mod search;
pub mod ui;

pub use admin::{Admin, Secret};
pub use connections::Connections;
pub use file::{LogFormat, Logging, ServerConfig, DEFAULT_CONFIG_PATH};
pub use flags::Overrides;
pub use limits::Limits;
pub use search::Search;
pub use ui::UiConfig;

use anyhow::Result;
use std::path::Path;

impl ServerConfig {
    /// File (named, or [`DEFAULT_CONFIG_PATH`] when it exists, else built-in defaults),
    /// then environment, then flags; validated.
    pub fn resolve(
        file: Option<&Path>,
        env: &dyn Fn(&str) -> Option<String>,
        overrides: &Overrides,
    ) -> Result<Self> {
        let named = file
            .map(Path::to_path_buf)
            .or_else(|| self::env::config_file(env));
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
}

#[cfg(test)]
mod tests;
