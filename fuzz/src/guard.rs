//! A per-input memory limit and the record of the input that broke it.
//!
//! The global allocator counts live bytes; an allocation that takes the total past the
//! limit is an out-of-memory finding: the current input is written out and the process
//! aborts (AFL++ records a crash). This catches a small input that asks for a huge buffer
//! long before the kernel's OOM killer would, and on any machine size.

use std::alloc::{GlobalAlloc, Layout, System};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicUsize, Ordering::SeqCst};
use std::sync::OnceLock;

/// Default limit on live heap bytes while one input runs.
pub const DEFAULT_MEMORY_LIMIT: usize = 1 << 30;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static LIMIT: AtomicUsize = AtomicUsize::new(0);
static TRIPPED: AtomicBool = AtomicBool::new(false);
static INPUT_PTR: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());
static INPUT_LEN: AtomicUsize = AtomicUsize::new(0);
static FINDINGS: OnceLock<PathBuf> = OnceLock::new();

/// The counting allocator (installed by the `vgloc-fuzz` binary).
pub struct Guarded;

fn grew(by: usize) {
    let now = LIVE.fetch_add(by, SeqCst) + by;
    let limit = LIMIT.load(SeqCst);
    if limit > 0 && now > limit && !TRIPPED.swap(true, SeqCst) {
        // From here on allocations pass (TRIPPED), so reporting may allocate.
        report(&format!(
            "out of memory: {now} live bytes after an allocation of {by} (limit {limit})"
        ));
    }
}

// SAFETY: every method hands its arguments unchanged to `System`'s and returns what it
// returns, so the memory keeps `System`'s guarantees; the counting beside it only touches
// atomics, and past the limit `report` saves the input and aborts the process.
unsafe impl GlobalAlloc for Guarded {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        grew(layout.size());
        // SAFETY: the caller keeps `alloc`'s contract (a non-zero-sized layout), which is
        // `System`'s.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        grew(layout.size());
        // SAFETY: as in `alloc`.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), SeqCst);
        // SAFETY: `ptr` came from this allocator with `layout`, hence from `System` with
        // it (every allocation above is `System`'s).
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > layout.size() {
            grew(new_size - layout.size());
        } else {
            LIVE.fetch_sub(layout.size() - new_size, SeqCst);
        }
        // SAFETY: as in `dealloc` for `ptr` and `layout`; `new_size` is the caller's,
        // under `realloc`'s contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Sets the limit on live heap bytes (0: none).
pub fn set_memory_limit(bytes: usize) {
    LIMIT.store(bytes, SeqCst);
}

/// Where findings (`crash-*`, `oom-*`, `hang-*` files) are written; unset, none are.
pub fn set_findings_dir(dir: PathBuf) {
    let _ = FINDINGS.set(dir);
}

/// Records `data` as the input now running, for [`report`].
pub fn set_current_input(data: &[u8]) {
    INPUT_LEN.store(data.len(), SeqCst);
    INPUT_PTR.store(data.as_ptr() as *mut u8, SeqCst);
}

/// Marks that no input is running.
pub fn clear_current_input() {
    INPUT_PTR.store(std::ptr::null_mut(), SeqCst);
}

/// Prints `why`, saves the running input to the findings folder, and aborts.
pub fn report(why: &str) -> ! {
    let kind = why.split(':').next().unwrap_or("crash").replace(' ', "-");
    eprintln!("vgloc-fuzz: {why}");
    let ptr = INPUT_PTR.load(SeqCst);
    if let (Some(dir), false) = (FINDINGS.get(), ptr.is_null()) {
        // SAFETY: `set_current_input` stored this pointer and length from one live slice,
        // and the driver keeps that slice alive (unchanged) until `clear_current_input`
        // nulls the pointer; it is only read here, just before the process ends.
        let data = unsafe { std::slice::from_raw_parts(ptr, INPUT_LEN.load(SeqCst)) };
        let path = dir.join(format!("{kind}-{}", crate::hex_digest(data)));
        match std::fs::write(&path, data) {
            Ok(()) => eprintln!("vgloc-fuzz: input saved to {}", path.display()),
            Err(e) => eprintln!("vgloc-fuzz: could not save the input: {e}"),
        }
    }
    std::process::abort()
}
