//! What the running service holds: [`AppState`] (the configuration, the HTTP-side slots
//! and series, and, once loaded, the [`service::Service`]) and the synchronous steps of a
//! request, below the routes that call them: [`service`] (the model, loading, describing),
//! [`versions`] (the database handle and its versions), [`search`], [`seq`] (sequences),
//! [`updates`] (adds and snapshots), [`near`] (the geographic prior) and [`public_path`].

pub mod near;
pub mod public_path;
pub mod search;
pub mod seq;
pub mod service;
pub mod updates;
pub mod versions;

use crate::query::cancel::{self, CancelToken};
use crate::server::config::ServerConfig;
use crate::server::http::backpressure::Backpressure;
use crate::server::http::errors::ApiError;
use crate::server::http::metrics::Metrics;
use crate::server::http::pixel_budget::PixelBudget;
use service::Service;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};

/// Shared by every handler (cheap to clone).
#[derive(Clone)]
pub struct AppState(Arc<Shared>);

/// The fields behind [`AppState`].
pub struct Shared {
    /// The configuration in force.
    pub config: ServerConfig,
    /// Prometheus series.
    pub metrics: Metrics,
    /// Admission and extraction slots.
    pub backpressure: Backpressure,
    /// Decoded pixels held by all requests at once.
    pub pixels: PixelBudget,
    service: OnceLock<Arc<Service>>,
    draining: AtomicBool,
}

impl std::ops::Deref for AppState {
    type Target = Shared;
    fn deref(&self) -> &Shared {
        &self.0
    }
}

impl AppState {
    /// State for `config`, with nothing loaded yet.
    pub fn new(config: ServerConfig) -> Self {
        let backpressure = Backpressure::new(config.limits.concurrency(), config.limits.queue);
        let pixels = PixelBudget::new(config.limits.max_inflight_pixels);
        AppState(Arc::new(Shared {
            pixels,
            config,
            metrics: Metrics::new(),
            backpressure,
            service: OnceLock::new(),
            draining: AtomicBool::new(false),
        }))
    }

    /// The loaded service, or 503 while loading or draining.
    pub fn service(&self) -> Result<Arc<Service>, ApiError> {
        if self.draining.load(Ordering::Acquire) {
            return Err(ApiError::not_ready("the server is shutting down"));
        }
        self.0
            .service
            .get()
            .cloned()
            .ok_or_else(|| ApiError::not_ready("the model and database are still loading"))
    }

    /// Installs the loaded service and publishes its gauges.
    pub fn set_service(&self, svc: Service) {
        let i = &svc.info;
        let m = &self.metrics;
        m.db_images.set(i.database_images as i64);
        m.db_memory.set(i.database_memory_bytes as i64);
        m.dim.set(i.descriptor_dim as i64);
        m.info
            .with_label_values(&[
                &i.model,
                &i.aggregator,
                &i.index_type,
                &i.version,
                &i.runtime,
            ])
            .set(1);
        if self.0.service.set(Arc::new(svc)).is_ok() && !self.draining.load(Ordering::Acquire) {
            m.ready.set(1);
        }
    }

    /// Marks the server as draining: `/readyz` turns 503, in-flight requests go on.
    pub fn begin_drain(&self) {
        self.draining.store(true, Ordering::Release);
        self.metrics.ready.set(0);
    }

    /// Runs CPU-heavy `f` on tokio's blocking pool, holding `permits` until it returns
    /// (even if the request is cancelled or times out meanwhile, so the slot counts stay
    /// true). `f` runs in a [`cancel::scope`] that the request's cancellation ends: its
    /// decodes stop early ([`crate::query::DecodeError::Cancelled`]). A panic in `f`
    /// becomes a 500.
    pub async fn run_blocking<T, P>(
        &self,
        permits: P,
        f: impl FnOnce() -> Result<T, ApiError> + Send + 'static,
    ) -> Result<T, ApiError>
    where
        T: Send + 'static,
        P: Send + 'static,
    {
        // Dropping this future (the request timed out, or its client went away) cancels
        // the token, and the decoders stop within a row of work instead of running on
        // for nobody with the slot held.
        let token = CancelToken::new();
        let _cancel = token.cancel_on_drop();
        tokio::task::spawn_blocking(move || {
            let _held = permits;
            cancel::scope(token, f)
        })
        .await
        .map_err(|e| ApiError::internal(format!("worker task failed: {e}")))?
    }
}
