//! What every request gets, whatever its route: an id (the `x-request-id` header of the
//! answer and a field of the request's log span), and the rest of its body drained after
//! an early answer, so that a client still uploading reads the answer instead of a reset.
//!
//! An answer sent before the body is read (415, 401, 429, 413 from the declared length...)
//! used to close the connection with the client's bytes unread; the kernel then resets it
//! and the client sees EPIPE or "connection reset" instead of the JSON error. Here the
//! handler gets the body through a [`Tap`] that hands whatever it left back, and the
//! remainder is read and discarded (at most `limits.max_body_bytes` in all, within the
//! request's timeout) while the answer is written.

use super::serve::ConnHandle;
use axum::body::{Body, Bytes, HttpBody};
use axum::extract::Request;
use axum::http::{header, HeaderMap, HeaderName, HeaderValue};
use axum::response::Response;
use hyper::body::{Frame, SizeHint};
use std::hash::BuildHasher;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::task::{Context, Poll};
use tokio::time::Instant;

/// The request-id header, read from requests and set on every answer.
pub const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// Longest client-given request id kept (longer ones are replaced).
pub const MAX_REQUEST_ID_LEN: usize = 64;

/// The client's `x-request-id` when it is 1 to [`MAX_REQUEST_ID_LEN`] printable ASCII
/// characters without spaces, else a new id unique within this process.
pub fn request_id(headers: &HeaderMap) -> HeaderValue {
    headers
        .get(&REQUEST_ID)
        .filter(|v| acceptable_id(v.as_bytes()))
        .cloned()
        .unwrap_or_else(new_id)
}

fn acceptable_id(b: &[u8]) -> bool {
    !b.is_empty() && b.len() <= MAX_REQUEST_ID_LEN && b.iter().all(|c| (0x21..=0x7e).contains(c))
}

/// A random per-process prefix and a counter: unique, and unlike across restarts.
fn new_id() -> HeaderValue {
    static PREFIX: OnceLock<u64> = OnceLock::new();
    static NEXT: AtomicU64 = AtomicU64::new(0);
    let prefix = *PREFIX.get_or_init(|| {
        std::collections::hash_map::RandomState::new().hash_one(std::process::id())
    });
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    HeaderValue::from_str(&format!("{prefix:016x}-{n:08x}")).expect("hex is a valid header")
}

/// What a handler left of the body when it dropped it.
struct Leftover {
    body: Body,
    read: u64,
    polled: bool,
}

type Slot = Arc<Mutex<Option<Leftover>>>;

/// The request body as the handler sees it; on drop, an unfinished body goes to the slot.
struct Tap {
    body: Option<Body>,
    read: u64,
    polled: bool,
    done: bool,
    slot: Slot,
}

impl HttpBody for Tap {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, axum::Error>>> {
        let this = &mut *self;
        this.polled = true;
        let Some(body) = this.body.as_mut() else {
            return Poll::Ready(None);
        };
        let r = Pin::new(body).poll_frame(cx);
        match &r {
            Poll::Ready(Some(Ok(f))) => {
                this.read += f.data_ref().map_or(0, |d| d.len() as u64);
            }
            // The end, or a broken body: nothing left to drain.
            Poll::Ready(_) => this.done = true,
            Poll::Pending => {}
        }
        r
    }

    fn is_end_stream(&self) -> bool {
        self.done || self.body.as_ref().is_none_or(|b| b.is_end_stream())
    }

    fn size_hint(&self) -> SizeHint {
        self.body
            .as_ref()
            .map_or_else(|| SizeHint::with_exact(0), |b| b.size_hint())
    }
}

impl Drop for Tap {
    fn drop(&mut self) {
        if let Some(body) = self.body.take() {
            if !self.done && !body.is_end_stream() {
                *self.slot.lock().expect("not poisoned") = Some(Leftover {
                    body,
                    read: self.read,
                    polled: self.polled,
                });
            }
        }
    }
}

/// The request's body limits, taken before the handler runs.
pub struct BodyPlan {
    slot: Slot,
    declared: Option<u64>,
    expects_continue: bool,
    conn: Option<ConnHandle>,
}

/// Gives the handler the body through a [`Tap`].
pub fn tap(req: Request) -> (Request, BodyPlan) {
    let h = req.headers();
    let plan = BodyPlan {
        slot: Slot::default(),
        declared: h
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok()?.trim().parse().ok()),
        expects_continue: h
            .get(header::EXPECT)
            .is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"100-continue")),
        conn: req.extensions().get::<ConnHandle>().cloned(),
    };
    let slot = plan.slot.clone();
    let req = req.map(|b| {
        Body::new(Tap {
            body: Some(b),
            read: 0,
            polled: false,
            done: false,
            slot,
        })
    });
    (req, plan)
}

impl BodyPlan {
    /// After the handler: drains what it left of the body in the background (the answer
    /// goes out meanwhile), at most `max_body` bytes in all and until `deadline`. When the
    /// rest cannot be drained (too long, or a client waiting for `100 Continue`), the
    /// answer says `Connection: close`.
    pub fn settle(self, resp: &mut Response, max_body: usize, deadline: Instant) {
        let Some(left) = self.slot.lock().expect("not poisoned").take() else {
            return;
        };
        let budget = (max_body as u64).saturating_sub(left.read);
        let too_long = self
            .declared
            .is_some_and(|len| len.saturating_sub(left.read) > budget);
        // A client that sent `Expect: 100-continue` and got no 100 sends no body.
        if too_long || (self.expects_continue && !left.polled) {
            resp.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
            return;
        }
        let busy = self.conn.map(|c| c.0.busy());
        tokio::spawn(async move {
            let _busy = busy;
            let _ = tokio::time::timeout_at(deadline, discard(left.body, budget)).await;
        });
    }
}

/// Reads `body` to its end, or until more than `budget` bytes came (then drops it, and
/// hyper closes the connection).
async fn discard(body: Body, budget: u64) {
    let mut body = body;
    let mut seen = 0u64;
    while let Some(Ok(frame)) = std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await
    {
        seen += frame.data_ref().map_or(0, |d| d.len() as u64);
        if seen > budget {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn client_ids_are_kept_only_when_short_and_printable() {
        let mut h = HeaderMap::new();
        h.insert(&REQUEST_ID, HeaderValue::from_static("abc-123_X"));
        assert_eq!(request_id(&h), "abc-123_X");
        for bad in ["", "has space", &"x".repeat(MAX_REQUEST_ID_LEN + 1)] {
            h.insert(&REQUEST_ID, HeaderValue::from_str(bad).unwrap());
            let id = request_id(&h);
            assert_ne!(id, bad);
            assert_eq!(id.len(), 25, "{id:?}");
        }
        h.insert(
            &REQUEST_ID,
            HeaderValue::from_bytes(b"caf\xc3\xa9").unwrap(),
        );
        assert_ne!(request_id(&h).as_bytes(), b"caf\xc3\xa9");
        assert_ne!(request_id(&HeaderMap::new()), request_id(&HeaderMap::new()));
    }
}
