//! libjpeg's decoder (mozjpeg's libjpeg-turbo, from `mozjpeg-sys`) driven directly, for
//! what a safe wrapper does not offer: the progress monitor. libjpeg calls it for every
//! row of every scan it reads, so a decode can be stopped from inside the C code when the
//! file has more scans than allowed (a progressive scan bomb: thousands of scans, each
//! walking every block of the image) or when its request was cancelled
//! ([`super::cancel`]). Fatal libjpeg errors, an exceeded limit and a cancellation unwind
//! out of the C code (compiled with `-fexceptions`, the `unwinding` feature) and come back
//! as a [`DecodeError`]; libjpeg's state is destroyed on every path.

use super::cancel;
use super::decode::DecodeError;
use mozjpeg_sys as ffi;
use std::os::raw::{c_int, c_ulong};

/// Why a decode unwound out of libjpeg.
enum Abort {
    /// libjpeg's own fatal error, with its message.
    Fatal(String),
    /// The file reached more scans than allowed (the scan being read).
    Scans(u32),
    /// The request was cancelled.
    Cancelled,
}

/// The progress manager libjpeg calls, with the limit it checks. `repr(C)` with the
/// manager first: libjpeg hands the callback `cinfo.progress`, which points here.
#[repr(C)]
struct Monitor {
    mgr: ffi::jpeg_progress_mgr,
    max_scans: u32,
}

/// Everything libjpeg points into, boxed so that the pointers stay valid.
struct State {
    cinfo: ffi::jpeg_decompress_struct,
    err: ffi::jpeg_error_mgr,
    monitor: Monitor,
}

/// Owns a created decompressor and destroys it, also while unwinding.
struct Decompressor(Box<State>);

impl Drop for Decompressor {
    fn drop(&mut self) {
        // SAFETY: `cinfo` was initialised by `jpeg_create_decompress` in `new` and is
        // destroyed once, here; destroying is valid in any state of the decompressor.
        unsafe { ffi::jpeg_destroy_decompress(&mut self.0.cinfo) };
    }
}

extern "C-unwind" fn error_exit(cinfo: &mut ffi::jpeg_common_struct) {
    let mut buffer = [0u8; 80];
    // SAFETY: `cinfo.err` is the error manager `new` installed (never null while libjpeg
    // runs); `format_message` writes at most 80 bytes (JMSG_LENGTH_MAX) into the buffer.
    // The binding declares the buffer `&[u8; 80]`, but the C function writes it, so it is
    // called through the signature it has.
    let msg = unsafe {
        match (*cinfo.err).format_message {
            Some(f) => {
                let f: unsafe extern "C-unwind" fn(&mut ffi::jpeg_common_struct, *mut u8) =
                    std::mem::transmute(f);
                f(cinfo, buffer.as_mut_ptr());
                let end = buffer.iter().position(|&c| c == 0).unwrap_or(buffer.len());
                String::from_utf8_lossy(&buffer[..end]).into_owned()
            }
            None => format!("libjpeg error {}", (*cinfo.err).msg_code),
        }
    };
    std::panic::resume_unwind(Box::new(Abort::Fatal(msg)));
}

/// Warnings (corrupt data libjpeg can go on from) and traces are not printed: the
/// completeness and size checks before decoding are what refuse a damaged upload.
extern "C-unwind" fn emit_message(_cinfo: &mut ffi::jpeg_common_struct, _level: c_int) {}

extern "C-unwind" fn progress(cinfo: &mut ffi::jpeg_common_struct) {
    // SAFETY: libjpeg calls this only through `cinfo.progress`, which `new` set to the
    // `Monitor` of the same `State` (repr(C), manager first), and only for the
    // decompressor of that state, whose `jpeg_decompress_struct` begins with the common
    // fields `cinfo` refers to.
    let (max_scans, scan) = unsafe {
        let monitor = &*(cinfo.progress as *const Monitor);
        let d = &*(cinfo as *const ffi::jpeg_common_struct as *const ffi::jpeg_decompress_struct);
        (monitor.max_scans, d.input_scan_number.max(0) as u32)
    };
    if scan > max_scans {
        std::panic::resume_unwind(Box::new(Abort::Scans(scan)));
    }
    if cancel::cancelled() {
        std::panic::resume_unwind(Box::new(Abort::Cancelled));
    }
}

impl Decompressor {
    /// A decompressor reading `bytes`, its header read.
    fn new(bytes: &[u8], max_scans: u32) -> Self {
        // SAFETY: an all-zero `jpeg_decompress_struct`, error manager and progress manager
        // are what libjpeg expects before `jpeg_std_error` / `jpeg_create_decompress`
        // (C code zero-fills or leaves them uninitialised the same way).
        let mut state: Box<State> = Box::new(unsafe { std::mem::zeroed() });
        // SAFETY: the state is boxed, so the pointers stored in `cinfo` (to `err` and
        // `monitor`) stay valid for the decompressor's life; `jpeg_mem_src` keeps a
        // pointer to `bytes`, which outlives `self` in every caller (`decode`).
        unsafe {
            let s = &mut *state;
            ffi::jpeg_std_error(&mut s.err);
            s.err.error_exit = Some(error_exit);
            s.err.emit_message = Some(emit_message);
            s.monitor.mgr.progress_monitor = Some(progress);
            s.monitor.max_scans = max_scans;
            s.cinfo.common.err = &mut s.err;
            ffi::jpeg_create_decompress(&mut s.cinfo);
            s.cinfo.common.progress = &mut s.monitor.mgr;
        }
        let mut dec = Decompressor(state);
        // SAFETY: see above; `bytes.len()` fits c_ulong on every supported target.
        unsafe {
            ffi::jpeg_mem_src(&mut dec.0.cinfo, bytes.as_ptr(), bytes.len() as c_ulong);
            ffi::jpeg_read_header(&mut dec.0.cinfo, 1);
        }
        dec
    }
}

/// Decodes `bytes` (a JPEG whose header says `width × height`) at 1/`d` of its size
/// (d = 1, 2, 4 or 8) to RGB rows, stopping at scan `max_scans + 1` or when the current
/// request is cancelled. Returns the decoded size and the pixels.
pub(crate) fn decode(
    bytes: &[u8],
    (width, height): (u32, u32),
    d: u32,
    max_scans: u32,
) -> Result<((u32, u32), Vec<u8>), DecodeError> {
    let run = || -> Result<((u32, u32), Vec<u8>), String> {
        let mut dec = Decompressor::new(bytes, max_scans);
        let c = &mut dec.0.cinfo;
        if (c.image_width, c.image_height) != (width, height) {
            return Err("the JPEG header changed between reads".into());
        }
        c.scale_num = 1;
        c.scale_denom = d;
        c.out_color_space = ffi::J_COLOR_SPACE::JCS_RGB;
        // SAFETY: the header was read; libjpeg checks the parameters set above.
        unsafe { ffi::jpeg_start_decompress(c) };
        let (w, h) = (c.output_width, c.output_height);
        if c.output_components != 3 || (w, h) != (width.div_ceil(d), height.div_ceil(d)) {
            return Err("unexpected decoded JPEG size".into());
        }
        let stride = w as usize * 3;
        let mut rgb = vec![0u8; stride * h as usize];
        while c.output_scanline < h {
            let at = c.output_scanline as usize * stride;
            let mut row = rgb[at..at + stride].as_mut_ptr();
            // SAFETY: one row pointer to `stride` writable bytes, and a count of one row.
            let n = unsafe { ffi::jpeg_read_scanlines(c, &mut row, 1) };
            if n == 0 {
                return Err("the JPEG has fewer rows than its height".into());
            }
        }
        // SAFETY: every scanline was read.
        unsafe { ffi::jpeg_finish_decompress(c) };
        Ok(((w, h), rgb))
    };
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(Ok(out)) => Ok(out),
        Ok(Err(msg)) => Err(DecodeError::Corrupt(msg)),
        Err(payload) => Err(match payload.downcast::<Abort>() {
            Ok(abort) => match *abort {
                Abort::Fatal(msg) => DecodeError::Corrupt(msg),
                Abort::Scans(scans) => DecodeError::TooManyScans {
                    scans,
                    max: max_scans,
                },
                Abort::Cancelled => DecodeError::Cancelled,
            },
            Err(other) => DecodeError::Corrupt(
                other
                    .downcast_ref::<String>()
                    .cloned()
                    .unwrap_or_else(|| "the JPEG decoder failed".into()),
            ),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::query::cancel::{scope, CancelToken};

    /// A progressive colour JPEG with libjpeg's progression (10 scans).
    fn progressive(w: usize, h: usize) -> Vec<u8> {
        let mut c = mozjpeg::Compress::new(mozjpeg::ColorSpace::JCS_RGB);
        c.set_size(w, h);
        // libjpeg's fixed script, not mozjpeg's search (which clears a script set before).
        c.set_optimize_scans(false);
        c.set_progressive_mode();
        let mut c = c.start_compress(Vec::new()).unwrap();
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| [(i % w * 4) as u8, (i / w * 5) as u8, 90])
            .collect();
        c.write_scanlines(&rgb).unwrap();
        c.finish().unwrap()
    }

    #[test]
    fn the_progress_monitor_stops_at_the_scan_limit() {
        let b = progressive(64, 48);
        let ((w, h), rgb) = decode(&b, (64, 48), 2, 10).unwrap();
        assert_eq!((w, h, rgb.len()), (32, 24, 32 * 24 * 3));
        // Full size too, and the pixels are the picture's (a ramp in red).
        let ((w, _), full) = decode(&b, (64, 48), 1, 10).unwrap();
        assert_eq!(w, 64);
        assert!(full[3 * 40].abs_diff(160) < 8, "{}", full[3 * 40]);
        // One scan too many for the limit: stopped while reading scan 4 of 10.
        match decode(&b, (64, 48), 2, 3) {
            Err(DecodeError::TooManyScans { scans: 4, max: 3 }) => {}
            other => panic!("unexpected {other:?}"),
        }
    }

    #[test]
    fn a_cancelled_request_stops_the_decode_and_errors_unwind_to_results() {
        let b = progressive(64, 48);
        let token = CancelToken::new();
        token.cancel();
        let r = scope(token, || decode(&b, (64, 48), 2, 100));
        assert!(matches!(r, Err(DecodeError::Cancelled)), "{r:?}");
        // The same decode outside the cancelled scope runs to the end.
        assert!(decode(&b, (64, 48), 2, 100).is_ok());
        // libjpeg's own fatal error (no SOI) and a header that disagrees with the caller.
        match decode(b"not a jpeg at all", (64, 48), 2, 100) {
            Err(DecodeError::Corrupt(m)) => assert!(m.contains("JPEG"), "{m}"),
            other => panic!("unexpected {other:?}"),
        }
        assert!(matches!(
            decode(&b, (65, 48), 2, 100),
            Err(DecodeError::Corrupt(_))
        ));
        // Cut in the middle of the scans: libjpeg's warning, grey fill, no panic.
        let cut = &b[..b.len() / 2];
        if let Ok(((w, h), _)) = decode(cut, (64, 48), 2, 100) {
            assert_eq!((w, h), (32, 24));
        }
    }
}
