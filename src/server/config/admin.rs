//! The `[admin]` section of the configuration: the bearer token of the endpoints that
//! change the database (kept out of logs and serialization) and where snapshots go.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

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
