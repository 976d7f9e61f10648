//! The `[connections]` section of the configuration: how long a connection may take to
//! send a request head or stay idle, and how many may be open at once (its `VGLOC_*`
//! variables are in [`super::env`]). The accept loop that applies them is
//! [`crate::server::http::serve`].

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// File descriptors kept free for everything that is not a client connection (the model
/// and database files, snapshots, served images, the runtime's own descriptors): at least
/// this many, or an eighth of the limit when that is more.
const RESERVED_FDS: u64 = 64;

/// Connection limits of `vgloc serve`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Connections {
    /// Time a client has, from the first byte of a request, to send its whole head (request
    /// line and headers), in milliseconds; past it the connection is closed.
    pub header_read_timeout_ms: u64,
    /// Time a connection may stay open without a request (before the first one and between
    /// keep-alive requests), in milliseconds; past it the connection is closed.
    pub idle_timeout_ms: u64,
    /// Most client connections open at once (0: from the open-file limit, see
    /// [`Connections::resolved_max`]). Past it new connections wait in the listen backlog
    /// until one closes: the server never runs out of file descriptors.
    pub max_connections: usize,
}

impl Default for Connections {
    fn default() -> Self {
        Connections {
            header_read_timeout_ms: 10_000,
            idle_timeout_ms: 60_000,
            max_connections: 0,
        }
    }
}

/// The soft open-file limit of this process (`RLIMIT_NOFILE`), if there is one.
pub fn open_file_limit() -> Option<u64> {
    #[cfg(unix)]
    {
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: `lim` is a live, writable `rlimit`, the only memory getrlimit writes, and
        // RLIMIT_NOFILE is a resource it knows (else it returns −1, handled below).
        let rc = unsafe { libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) };
        if rc == 0 && lim.rlim_cur != libc::RLIM_INFINITY {
            return Some(lim.rlim_cur);
        }
        None
    }
    #[cfg(not(unix))]
    None
}

/// Connections that fit in `fd_limit` descriptors next to the reserve.
fn fit(fd_limit: u64) -> usize {
    let reserve = RESERVED_FDS.max(fd_limit / 8);
    fd_limit.saturating_sub(reserve).clamp(1, 1 << 20) as usize
}

impl Connections {
    /// Checks ranges; the error names the key.
    pub fn validate(&self) -> Result<()> {
        for (key, v) in [
            ("header_read_timeout_ms", self.header_read_timeout_ms),
            ("idle_timeout_ms", self.idle_timeout_ms),
        ] {
            if v == 0 || v > 3_600_000 {
                bail!("connections.{key} must be between 1 and 3600000 (got {v})");
            }
        }
        if self.max_connections > 1 << 20 {
            bail!(
                "connections.max_connections must be at most 1048576 (got {})",
                self.max_connections
            );
        }
        if let Some(limit) = open_file_limit() {
            if self.max_connections > 0 && self.max_connections as u64 > limit {
                bail!(
                    "connections.max_connections = {} is over the open-file limit {limit} \
                     (ulimit -n): lower it, raise the limit, or set 0 to size it from the limit",
                    self.max_connections
                );
            }
        }
        Ok(())
    }

    /// `max_connections`, with 0 resolved from the open-file limit: the limit less a
    /// reserve of max(64, limit / 8) descriptors (4096 without a limit).
    pub fn resolved_max(&self) -> usize {
        if self.max_connections > 0 {
            return self.max_connections;
        }
        open_file_limit().map_or(4096, fit)
    }

    /// The header-read timeout.
    pub fn header_read_timeout(&self) -> Duration {
        Duration::from_millis(self.header_read_timeout_ms)
    }

    /// The idle timeout.
    pub fn idle_timeout(&self) -> Duration {
        Duration::from_millis(self.idle_timeout_ms)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_are_validated_and_the_default_fits_the_descriptors() {
        assert!(Connections::default().validate().is_ok());
        for bad in [
            Connections {
                header_read_timeout_ms: 0,
                ..Default::default()
            },
            Connections {
                idle_timeout_ms: 3_600_001,
                ..Default::default()
            },
        ] {
            let e = bad.validate().unwrap_err().to_string();
            assert!(e.contains("connections."), "{e}");
        }
        assert_eq!(fit(1024), 1024 - 128);
        assert_eq!(fit(256), 256 - 64);
        assert_eq!(fit(10), 1);
        if let Some(limit) = open_file_limit() {
            assert!((Connections::default().resolved_max() as u64) < limit);
            let over = Connections {
                max_connections: (limit + 1).min(1 << 20) as usize,
                ..Default::default()
            };
            if limit < 1 << 20 {
                let e = over.validate().unwrap_err().to_string();
                assert!(e.contains("ulimit -n"), "{e}");
            }
        }
    }

    #[test]
    fn environment_variables_set_the_section() {
        let mut c = Connections::default();
        let env = |k: &str| match k {
            "VGLOC_IDLE_TIMEOUT_MS" => Some("1500".to_string()),
            "VGLOC_MAX_CONNECTIONS" => Some("7".to_string()),
            _ => None,
        };
        c.apply_env(&env).unwrap();
        assert_eq!((c.idle_timeout_ms, c.max_connections), (1500, 7));
        let bad = |k: &str| (k == "VGLOC_HEADER_READ_TIMEOUT_MS").then(|| "soon".to_string());
        let e = c.apply_env(&bad).unwrap_err().to_string();
        assert!(e.contains("VGLOC_HEADER_READ_TIMEOUT_MS"), "{e}");
    }
}
