//! The command-line layer of the configuration: `vgloc serve`'s flags, applied last.

use super::file::ServerConfig;
use crate::model::runtime::RuntimeChoice;
use std::path::PathBuf;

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

impl ServerConfig {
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
}
