//! What the accept loop reports about client connections: why the server closed one
//! itself, and the Prometheus series of connections (`vgloc_connections_*`). Their limits
//! are the `[connections]` section, [`crate::server::config::Connections`].

use prometheus::{IntCounterVec, IntGauge, Opts, Registry};

/// Why the server closed a connection itself.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloseReason {
    /// The request head was not complete within `header_read_timeout_ms`.
    HeaderTimeout,
    /// No request came within `idle_timeout_ms`.
    IdleTimeout,
    /// Shutdown began while no request was running on it.
    Shutdown,
}

impl CloseReason {
    /// The `reason` label.
    pub fn label(self) -> &'static str {
        match self {
            CloseReason::HeaderTimeout => "header_timeout",
            CloseReason::IdleTimeout => "idle_timeout",
            CloseReason::Shutdown => "shutdown",
        }
    }
}

/// Series of client connections.
#[derive(Clone)]
pub struct ConnMetrics {
    /// `vgloc_connections_open`: client connections open now.
    pub open: IntGauge,
    /// `vgloc_connections_closed_total{reason}`: connections the server closed itself.
    pub closed: IntCounterVec,
}

impl ConnMetrics {
    /// Creates the series and registers them in `r`.
    pub fn register(r: &Registry) -> Self {
        let open = IntGauge::new("vgloc_connections_open", "Client connections open now")
            .expect("valid metric");
        let closed = IntCounterVec::new(
            Opts::new(
                "vgloc_connections_closed_total",
                "Connections closed by the server: header_timeout, idle_timeout or shutdown",
            ),
            &["reason"],
        )
        .expect("valid metric");
        for reason in ["header_timeout", "idle_timeout", "shutdown"] {
            closed.with_label_values(&[reason]);
        }
        r.register(Box::new(open.clone())).expect("unique");
        r.register(Box::new(closed.clone())).expect("unique");
        ConnMetrics { open, closed }
    }

    /// Counts one connection closed for `reason`.
    pub fn closed(&self, reason: CloseReason) {
        self.closed.with_label_values(&[reason.label()]).inc();
    }
}
