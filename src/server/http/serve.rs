//! The accept loop of `vgloc serve`: hyper's HTTP/1.1 connection builder on our own loop,
//! so that every connection has a header-read and an idle timeout, their number is
//! bounded, and shutdown closes idle connections at once.
//!
//! hyper's own `header_read_timeout` starts when a connection is ready for a request head,
//! idle or not, so it cannot tell "idle between keep-alive requests" from "sending a head
//! slowly"; each connection's [`Tracker`] tells them apart instead: bytes arriving on an
//! idle connection start the head clock, the router taking the request stops it, and the
//! response body being dropped (all of it written) makes the connection idle again.

use super::connections::{CloseReason, ConnMetrics};
use crate::server::config::Connections;
use axum::body::Body;
use axum::extract::Request;
use axum::Router;
use http_body_util::BodyExt;
use hyper::body::Incoming;
use hyper_util::rt::TokioIo;
use std::convert::Infallible;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Notify, OwnedSemaphorePermit, Semaphore};
use tokio::time::Instant;
use tower::ServiceExt;

/// Where a connection stands.
#[derive(Debug, Clone, Copy)]
enum Phase {
    /// No request since this instant.
    Idle(Instant),
    /// The first byte of a request head came at this instant; the head is not complete.
    Head(Instant),
    /// This many requests are being answered (their response bodies not yet dropped).
    Busy(usize),
}

/// The phase of one connection, shared by its IO, its requests and its task.
pub struct Tracker {
    phase: Mutex<Phase>,
    /// Response bytes were written but not yet flushed to the socket: the body of a
    /// finished response can be dropped while hyper still holds its last bytes.
    unflushed: AtomicBool,
    changed: Notify,
}

impl Tracker {
    fn new() -> Self {
        Tracker {
            phase: Mutex::new(Phase::Idle(Instant::now())),
            unflushed: AtomicBool::new(false),
            changed: Notify::new(),
        }
    }

    fn set(&self, f: impl FnOnce(Phase) -> Phase) {
        let mut p = self.phase.lock().expect("not poisoned");
        *p = f(*p);
        drop(p);
        self.changed.notify_one();
    }

    fn bytes_arrived(&self) {
        if matches!(*self.phase.lock().expect("not poisoned"), Phase::Idle(_)) {
            self.set(|p| match p {
                Phase::Idle(_) => Phase::Head(Instant::now()),
                other => other,
            });
        }
    }

    /// Marks a request (or work tied to it, such as draining its body) as running until
    /// the guard is dropped: the connection has no timeout and is not closed by shutdown
    /// meanwhile.
    pub fn busy(self: &Arc<Self>) -> BusyGuard {
        self.set(|p| match p {
            Phase::Busy(n) => Phase::Busy(n + 1),
            _ => Phase::Busy(1),
        });
        BusyGuard(self.clone())
    }

    /// No request is running and every response byte reached the socket: closing now
    /// loses nothing that was answered.
    fn quiet(&self) -> bool {
        !matches!(*self.phase.lock().expect("not poisoned"), Phase::Busy(_))
            && !self.unflushed.load(Ordering::Acquire)
    }

    fn wrote(&self) {
        self.unflushed.store(true, Ordering::Release);
    }

    fn flushed(&self) {
        if self.unflushed.swap(false, Ordering::AcqRel) {
            self.changed.notify_one();
        }
    }

    /// When the connection times out in its present phase, and why.
    fn deadline(&self, limits: &Connections) -> Option<(Instant, CloseReason)> {
        match *self.phase.lock().expect("not poisoned") {
            Phase::Idle(t) => Some((t + limits.idle_timeout(), CloseReason::IdleTimeout)),
            Phase::Head(t) => Some((t + limits.header_read_timeout(), CloseReason::HeaderTimeout)),
            Phase::Busy(_) => None,
        }
    }
}

/// A running request of a connection; see [`Tracker::busy`].
pub struct BusyGuard(Arc<Tracker>);

impl Drop for BusyGuard {
    fn drop(&mut self) {
        self.0.set(|p| match p {
            Phase::Busy(n) if n > 1 => Phase::Busy(n - 1),
            _ => Phase::Idle(Instant::now()),
        });
    }
}

/// The connection's tracker, in each request's extensions (absent when the router runs
/// under another server, e.g. in unit tests).
#[derive(Clone)]
pub struct ConnHandle(pub Arc<Tracker>);

/// A socket that tells its tracker when bytes arrive.
struct Watched {
    io: TcpStream,
    tracker: Arc<Tracker>,
}

impl AsyncRead for Watched {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let r = Pin::new(&mut self.io).poll_read(cx, buf);
        if buf.filled().len() > before {
            self.tracker.bytes_arrived();
        }
        r
    }
}

impl AsyncWrite for Watched {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        self.tracker.wrote();
        Pin::new(&mut self.io).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        let r = Pin::new(&mut self.io).poll_flush(cx);
        if r.is_ready() {
            self.tracker.flushed();
        }
        r
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[std::io::IoSlice<'_>],
    ) -> Poll<std::io::Result<usize>> {
        self.tracker.wrote();
        Pin::new(&mut self.io).poll_write_vectored(cx, bufs)
    }
    fn is_write_vectored(&self) -> bool {
        self.io.is_write_vectored()
    }
}

/// What every connection task shares.
#[derive(Clone)]
pub struct Shared {
    /// The routes.
    pub app: Router,
    /// Timeouts and the connection bound.
    pub limits: Connections,
    /// Connection series.
    pub metrics: ConnMetrics,
    /// Turns true when shutdown begins.
    pub stop: watch::Receiver<bool>,
}

/// Accepts connections while a slot of `slots` is free, until `shared.stop` turns true;
/// then drops the listener (new connections are refused).
pub async fn accept_loop(listener: TcpListener, slots: Arc<Semaphore>, shared: Shared) {
    let mut stop = shared.stop.clone();
    loop {
        let permit = tokio::select! {
            p = slots.clone().acquire_owned() => p.expect("the slots are never closed"),
            _ = stopped(&mut stop) => break,
        };
        let stream = tokio::select! {
            r = listener.accept() => match r {
                Ok((s, _)) => s,
                Err(e) => {
                    // EMFILE and the like: the reserve ran out; wait for descriptors to close
                    // instead of spinning.
                    tracing::warn!("accepting a connection failed: {e}");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
            _ = stopped(&mut stop) => break,
        };
        tokio::spawn(connection(stream, permit, shared.clone()));
    }
}

/// Serves one connection until it closes, times out, or shutdown finds it idle.
async fn connection(stream: TcpStream, _slot: OwnedSemaphorePermit, shared: Shared) {
    let _ = stream.set_nodelay(true);
    let tracker = Arc::new(Tracker::new());
    let io = TokioIo::new(Watched {
        io: stream,
        tracker: tracker.clone(),
    });
    let app = shared.app.clone();
    let t = tracker.clone();
    let svc = hyper::service::service_fn(move |mut req: Request<Incoming>| {
        let guard = t.busy();
        req.extensions_mut().insert(ConnHandle(t.clone()));
        let app = app.clone();
        async move {
            let resp = app
                .oneshot(req.map(Body::new))
                .await
                .unwrap_or_else(|e| match e {});
            // The guard lives as long as the response body: hyper drops it once written.
            Ok::<_, Infallible>(resp.map(|b| {
                Body::new(b.map_frame(move |f| {
                    let _held = &guard;
                    f
                }))
            }))
        }
    });
    let mut builder = hyper::server::conn::http1::Builder::new();
    builder.header_read_timeout(None);
    let conn = builder.serve_connection(io, svc);
    tokio::pin!(conn);
    let _open = super::metrics::GaugeGuard::new(&shared.metrics.open);
    let mut stop = shared.stop.clone();
    let mut draining = false;
    loop {
        let changed = tracker.changed.notified();
        let deadline = tracker.deadline(&shared.limits);
        let sleep = tokio::time::sleep_until(deadline.map_or_else(far_future, |d| d.0));
        tokio::select! {
            r = conn.as_mut() => {
                if let Err(e) = r {
                    tracing::debug!("connection ended: {e}");
                }
                return;
            }
            _ = sleep, if deadline.is_some() => {
                // The phase may have moved on since the deadline was computed.
                if let Some((d, reason)) = tracker.deadline(&shared.limits) {
                    if d <= Instant::now() {
                        tracing::debug!(reason = reason.label(), "closing a connection");
                        shared.metrics.closed(reason);
                        return;
                    }
                }
            }
            _ = changed => {}
            _ = stopped(&mut stop), if !draining => {
                draining = true;
                conn.as_mut().graceful_shutdown();
            }
        }
        if draining && tracker.quiet() {
            // Idle, or half a request head: nothing that was answered is lost.
            shared.metrics.closed(CloseReason::Shutdown);
            return;
        }
    }
}

/// Completes once `stop` is true (the guard `wait_for` gives is not `Send`).
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

fn far_future() -> Instant {
    Instant::now() + Duration::from_secs(86_400)
}
