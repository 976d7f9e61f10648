//! The retrieval service behind `vgloc serve`: axum on tokio, one model and one database
//! loaded at start-up, `POST /localize` answering ranked geotagged candidates. Each folder
//! is one concern, and each imports only those below it:
//!
//! - [`lifecycle`]: binding, the background load, serving and draining on SIGTERM.
//! - [`routes`]: the route handlers, one file per route family, and [`routes::router`].
//! - [`state`]: [`state::AppState`] and the loaded model and database
//!   ([`state::service::Service`]) with the synchronous steps of a request.
//! - [`http`]: connections, the per-request layer, backpressure, the pixel budget, JSON
//!   errors and metrics — nothing there knows what a localization is.
//! - [`config`]: TOML, `VGLOC_*` variables and flags, one file per section.
//!
//! The listener is bound before the model and database load, so `/healthz` answers at once
//! and `/readyz` (and `/localize`) answer 503 until loading finishes.

pub mod config;
pub mod http;
pub mod lifecycle;
pub mod routes;
pub mod state;

pub use config::ServerConfig;
pub use lifecycle::{run, shutdown_signal, Server};
pub use routes::{router, ROUTES};
pub use state::AppState;

// The paths these modules had before `server/` was split into folders (used by tests/ and
// fuzz/).
pub use routes::localize_seq as seq_route;
pub use routes::{params, position, request_body, upload};
pub use state::service;
