//! Stopping work nobody waits for any more: a request that times out (or whose client goes
//! away) drops its future, but the decode it started on a blocking thread would run on to
//! the end. The server runs that work inside [`scope`] with a [`CancelToken`] that its
//! future cancels when dropped ([`CancelToken::cancel_on_drop`]); the decoders and the
//! pipeline between its stages ask [`check`] and stop with [`DecodeError::Cancelled`].
//! Work outside a scope (the CLI's `index`, `eval`) is never cancelled.

use super::decode::DecodeError;
use std::cell::RefCell;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A flag shared by a request's future and the thread doing its work.
#[derive(Debug, Clone, Default)]
pub struct CancelToken(Arc<AtomicBool>);

impl CancelToken {
    /// A token not cancelled yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks the work to stop.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// Whether [`CancelToken::cancel`] was called.
    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// A guard that cancels the token when dropped: held by the request's future, so a
    /// timeout (which drops the future) stops the work it started.
    pub fn cancel_on_drop(&self) -> CancelOnDrop {
        CancelOnDrop(self.clone())
    }
}

/// Cancels its token when dropped ([`CancelToken::cancel_on_drop`]).
#[derive(Debug)]
pub struct CancelOnDrop(CancelToken);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

thread_local! {
    static CURRENT: RefCell<Option<CancelToken>> = const { RefCell::new(None) };
}

/// Runs `f` with `token` as this thread's current token (what [`check`] reads), restoring
/// the previous one afterwards, also when `f` panics.
pub fn scope<T>(token: CancelToken, f: impl FnOnce() -> T) -> T {
    struct Restore(Option<CancelToken>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let prev = self.0.take();
            CURRENT.with(|c| *c.borrow_mut() = prev);
        }
    }
    let _restore = Restore(CURRENT.with(|c| c.borrow_mut().replace(token)));
    f()
}

/// Whether the current scope's work was cancelled (false outside any scope).
pub fn cancelled() -> bool {
    CURRENT.with(|c| c.borrow().as_ref().is_some_and(CancelToken::is_cancelled))
}

/// [`DecodeError::Cancelled`] once the current scope's work was cancelled.
pub fn check() -> Result<(), DecodeError> {
    if cancelled() {
        Err(DecodeError::Cancelled)
    } else {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_scope_sees_its_token_and_only_while_it_runs() {
        assert!(check().is_ok(), "no scope: never cancelled");
        let token = CancelToken::new();
        let guard = token.cancel_on_drop();
        scope(token.clone(), || {
            assert!(check().is_ok());
            drop(guard);
            assert!(matches!(check(), Err(DecodeError::Cancelled)));
            // A nested scope with a fresh token hides the outer one, then gives it back.
            scope(CancelToken::new(), || assert!(!cancelled()));
            assert!(cancelled());
        });
        assert!(!cancelled(), "the scope's token is gone after it");
        // A panic inside the scope restores the previous token too.
        let t = CancelToken::new();
        t.cancel();
        let _ = std::panic::catch_unwind(|| scope(t, || panic!("boom")));
        assert!(!cancelled());
    }
}
