//! Start-up and shutdown of `vgloc serve`: binding, the background load of the model and
//! database (a load error or a panic ends the process with the reason), the accept loop of
//! [`super::http::serve`], and draining on SIGINT / SIGTERM.

use super::config::ServerConfig;
use super::http::serve;
use super::routes::router;
use super::state::service::Service;
use super::state::AppState;
use anyhow::{Context, Result};
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{watch, Semaphore};

/// A bound, not yet running server.
pub struct Server {
    listener: std::net::TcpListener,
    state: AppState,
}

impl Server {
    /// Validates `config`, reads the admin token file (if any) and binds its address
    /// (port 0: any free port).
    pub fn bind(config: ServerConfig) -> Result<Server> {
        let mut config = config;
        config.validate()?;
        config.admin.resolve_token()?;
        if config.admin.token.is_none() {
            tracing::info!("no admin token: POST /v1/images and /v1/snapshot answer 403");
        }
        let addr = config.bind_addr()?;
        let listener =
            std::net::TcpListener::bind(addr).with_context(|| format!("binding {addr}"))?;
        listener.set_nonblocking(true)?;
        Ok(Server {
            listener,
            state: AppState::new(config),
        })
    }

    /// The address actually bound.
    pub fn local_addr(&self) -> SocketAddr {
        self.listener
            .local_addr()
            .expect("a bound socket has an address")
    }

    /// The shared state.
    pub fn state(&self) -> &AppState {
        &self.state
    }

    /// Loads the model and database in the background and serves until `shutdown`
    /// completes, then stops accepting, closes idle connections at once and lets in-flight
    /// requests finish (for at most the request timeout plus 5 s). Fails, after the same
    /// shutdown, if loading fails or panics.
    pub async fn run(self, shutdown: impl Future<Output = ()> + Send + 'static) -> Result<()> {
        let state = self.state.clone();
        let listener = tokio::net::TcpListener::from_std(self.listener)?;
        let mut loader = tokio::task::spawn_blocking({
            let state = state.clone();
            move || load(&state)
        });
        let limits = state.config.connections.clone();
        let max = limits.resolved_max();
        tracing::info!(
            max_connections = max,
            header_read_timeout_ms = limits.header_read_timeout_ms,
            idle_timeout_ms = limits.idle_timeout_ms,
            "accepting connections"
        );
        let slots = Arc::new(Semaphore::new(max));
        let (stop_tx, stop_rx) = watch::channel(false);
        let shared = serve::Shared {
            app: router(state.clone()),
            limits,
            metrics: state.metrics.conns.clone(),
            stop: stop_rx,
        };
        let accept = tokio::spawn(serve::accept_loop(listener, slots.clone(), shared));
        let failure = tokio::select! {
            _ = shutdown => {
                tracing::info!("shutdown signal: finishing in-flight requests");
                None
            }
            e = load_failure(&mut loader) => {
                tracing::error!("start-up failed: {e:#}");
                Some(e)
            }
        };
        state.begin_drain();
        let _ = stop_tx.send(true);
        let _ = accept.await;
        // Every open connection holds a slot: all of them back means all closed.
        let grace = state.config.limits.timeout() + Duration::from_secs(5);
        let all = u32::try_from(max).unwrap_or(u32::MAX);
        if tokio::time::timeout(grace, slots.acquire_many(all))
            .await
            .is_err()
        {
            tracing::warn!(
                in_flight = state.metrics.in_flight.get(),
                "requests still running {} s after shutdown began; exiting anyway",
                grace.as_secs()
            );
        }
        loader.abort();
        failure.map_or(Ok(()), Err)
    }
}

/// Loads the model and database and installs them in `state`.
fn load(state: &AppState) -> Result<()> {
    let cfg = &state.config;
    let db = cfg.db.clone().expect("validated: db is set");
    let t = std::time::Instant::now();
    let runtime = cfg.runtime_options(rayon::current_num_threads());
    let svc = Service::load(&db, cfg.model.as_deref(), &runtime)?;
    tracing::info!(
        images = svc.info.database_images,
        dim = svc.info.descriptor_dim,
        model = %svc.info.model,
        runtime = %svc.info.runtime,
        secs = t.elapsed().as_secs_f32(),
        "model and database loaded; ready"
    );
    if let Some(s) = &svc.seq {
        let max = cfg.limits.max_seq_frames;
        if s.aggregator.fixed_frames() && s.window.len > max {
            tracing::warn!(
                "{} sequences have {} frames but limits.max_seq_frames = {max}: \
                 POST /localize-seq cannot succeed; raise max_seq_frames",
                s.aggregator,
                s.window.len
            );
        }
    }
    state.set_service(svc);
    Ok(())
}

/// Completes with the reason when the loader fails or panics; never when it succeeds.
async fn load_failure(loader: &mut tokio::task::JoinHandle<Result<()>>) -> anyhow::Error {
    match loader.await {
        Ok(Ok(())) => std::future::pending().await,
        Ok(Err(e)) => e.context("loading the model and database"),
        Err(e) if e.is_panic() => {
            let p = e.into_panic();
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic without a message".into());
            anyhow::anyhow!("loading the model and database panicked: {msg}")
        }
        Err(e) => anyhow::anyhow!("the loader task failed: {e}"),
    }
}

/// Completes on SIGINT (Ctrl-C) or SIGTERM.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

thread_local! {
    static LOG_GUARD: std::cell::RefCell<Option<tracing::dispatcher::DefaultGuard>> =
        const { std::cell::RefCell::new(None) };
}

fn use_dispatch(d: &tracing::Dispatch) {
    let guard = tracing::dispatcher::set_default(d);
    LOG_GUARD.with(|g| *g.borrow_mut() = Some(guard));
}

/// Runs the service until SIGINT/SIGTERM. Prints `listening on http://ADDR` on stdout
/// once bound. `log` (when given) becomes the log subscriber of the runtime's threads.
pub fn run(config: ServerConfig, log: Option<tracing::Dispatch>) -> Result<()> {
    if let Some(d) = &log {
        use_dispatch(d);
    }
    let mut builder = tokio::runtime::Builder::new_multi_thread();
    builder.enable_all().thread_name("vgloc-serve");
    if let Some(d) = log {
        builder.on_thread_start(move || use_dispatch(&d));
    }
    let rt = builder.build().context("starting the tokio runtime")?;
    let server = Server::bind(config)?;
    let addr = server.local_addr();
    tracing::info!(%addr, "listening; loading the model and database");
    {
        use std::io::Write;
        let mut out = std::io::stdout().lock();
        writeln!(out, "listening on http://{addr}")?;
        out.flush()?;
    }
    let result = rt.block_on(server.run(shutdown_signal()));
    // Extractions of timed-out requests may still run; do not wait long for them.
    rt.shutdown_timeout(Duration::from_secs(1));
    tracing::info!("stopped");
    result
}
