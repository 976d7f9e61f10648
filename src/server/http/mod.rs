//! HTTP plumbing that knows nothing of localization: the accept loop and its connections
//! ([`serve`], [`connections`]), what every request goes through ([`observe`], [`request`]),
//! admission and extraction slots ([`backpressure`]), the decoded-pixel budget across
//! requests ([`pixel_budget`]), the JSON errors ([`errors`]) and the Prometheus series
//! ([`metrics`]).

pub mod backpressure;
pub mod connections;
pub mod errors;
pub mod metrics;
pub mod observe;
pub mod pixel_budget;
pub mod request;
pub mod serve;
