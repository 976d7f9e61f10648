//! The decoded-pixel budgets against the real `vgloc serve` binary (a child process, whose
//! peak resident memory is read from `/proc`): a request's frames may decode to at most
//! `limits.max_request_pixels` in total, frames are decoded and reduced to the model's
//! input one at a time, and all requests together hold at most
//! `limits.max_inflight_pixels` decoded pixels. The bounds checked are memory bounds:
//! the fixture's server idles near 50 MB, a decoded 40 MP frame is 120 MB of RGB.

use crate::common;

use common::child::ChildServer;
use common::{http::*, server::*, spec::*};
use vgloc::sequence::SeqAggregator;

/// A PNG of `w` × `h` black pixels of `color` at `depth`, written a row at a time (a 40 MP
/// 16-bit RGBA one is 320 MB raw and about 0.3 MB compressed).
fn black_png(w: u32, h: u32, color: png::ColorType, depth: png::BitDepth) -> Vec<u8> {
    use std::io::Write;
    /// The encoder's stream writer owns its output: a handle to a shared buffer.
    struct Shared(std::rc::Rc<std::cell::RefCell<Vec<u8>>>);
    impl Write for Shared {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.borrow_mut().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }
    let out = std::rc::Rc::new(std::cell::RefCell::new(Vec::new()));
    let mut enc = png::Encoder::new(Shared(out.clone()), w, h);
    enc.set_color(color);
    enc.set_depth(depth);
    let bytes_pp = color.samples()
        * if depth == png::BitDepth::Sixteen {
            2
        } else {
            1
        };
    let row = vec![0u8; w as usize * bytes_pp];
    let mut stream = enc.write_header().unwrap().into_stream_writer().unwrap();
    for _ in 0..h {
        stream.write_all(&row).unwrap();
    }
    stream.finish().unwrap();
    out.take()
}

fn forty_mp(color: png::ColorType, depth: png::BitDepth) -> Vec<u8> {
    black_png(6000, 6666, color, depth)
}

fn mb(bytes: u64) -> u64 {
    bytes >> 20
}

/// A server over `db` with a 2 MB body limit and `env` on top.
fn server(db: &std::path::Path, name: &str, env: &[(&str, &str)]) -> ChildServer {
    let mut all = vec![("VGLOC_MAX_BODY_BYTES", "2000000")];
    all.extend_from_slice(env);
    ChildServer::start(db, &all, &fixture().dir.join(format!("{name}.log")))
}

#[test]
fn sixteen_40_megapixel_frames_are_refused_from_their_headers() {
    let _alone = common::alone();
    let (seq_db, _) = seq_database(SeqAggregator::Mean, 3);
    let mut s = server(&seq_db, "budget-seq16", &[]);
    let frame = forty_mp(png::ColorType::Grayscale, png::BitDepth::Eight);
    let frames: Vec<(&str, &[u8])> = (0..16).map(|_| ("frame", frame.as_slice())).collect();
    let (ct, body) = multipart(&frames);
    assert!(body.len() < 2_000_000, "{} bytes", body.len());
    let r = post(s.addr, "/localize-seq", Some(&ct), &body);
    let peak = s.peak_rss();
    eprintln!(
        "16 × 40 MP frames: {} {}, server peak RSS {} MB",
        r.status,
        r.code(),
        mb(peak)
    );
    assert_eq!(
        (r.status, r.code().as_str()),
        (413, "too_many_pixels"),
        "{}",
        r.text()
    );
    assert!(r.text().contains("max_request_pixels"), "{}", r.text());
    conforms("post", Some("/localize-seq"), &r);
    assert!(s.running(), "the server died");
    // Nothing was decoded: the sizes come from the headers.
    assert!(peak < 256 << 20, "peak RSS {} MB", mb(peak));
}

#[test]
fn a_sequence_within_the_budget_is_decoded_one_frame_at_a_time() {
    let _alone = common::alone();
    let (seq_db, _) = seq_database(SeqAggregator::Mean, 3);
    let mut s = server(&seq_db, "budget-seq3", &[("VGLOC_MAX_CONCURRENT", "1")]);
    let frame = forty_mp(png::ColorType::Rgb, png::BitDepth::Eight);
    let (ct, body) = multipart(&[("frame", &frame), ("frame", &frame), ("frame", &frame)]);
    let before = s.peak_rss();
    let r = post(s.addr, "/localize-seq", Some(&ct), &body);
    let peak = s.peak_rss();
    eprintln!(
        "3 × 40 MP frames: {}, server peak RSS {} MB (before {} MB)",
        r.status,
        mb(peak),
        mb(before)
    );
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("post", Some("/localize-seq"), &r);
    assert!(s.running(), "the server died");
    // One decoded frame (120 MB of RGB) at a time, not three (360 MB).
    assert!(peak < before + (220 << 20), "peak RSS {} MB", mb(peak));
}

#[test]
fn a_16_bit_rgba_40_megapixel_png_decodes_without_a_16_bit_copy() {
    let _alone = common::alone();
    let f = fixture();
    let mut s = server(&f.db_path, "budget-png16", &[("VGLOC_MAX_CONCURRENT", "1")]);
    let body = forty_mp(png::ColorType::Rgba, png::BitDepth::Sixteen);
    assert!(body.len() < 2_000_000, "{} bytes", body.len());
    let before = s.peak_rss();
    let r = post(s.addr, "/localize", Some("image/png"), &body);
    let peak = s.peak_rss();
    eprintln!(
        "16-bit RGBA 40 MP PNG ({} KB): {}, server peak RSS {} MB (before {} MB)",
        body.len() >> 10,
        r.status,
        mb(peak),
        mb(before)
    );
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("post", Some("/localize"), &r);
    assert!(s.running(), "the server died");
    // 8-bit RGB only (120 MB), not RGBA16 plus RGB (440 MB).
    assert!(peak < before + (220 << 20), "peak RSS {} MB", mb(peak));
}

#[test]
fn concurrent_requests_share_the_in_flight_pixel_budget() {
    let _alone = common::alone();
    let f = fixture();
    let env = [
        ("VGLOC_MAX_CONCURRENT", "4"),
        ("VGLOC_MAX_INFLIGHT_PIXELS", "40000000"),
    ];
    let mut s = server(&f.db_path, "budget-inflight", &env);
    let body = forty_mp(png::ColorType::Rgb, png::BitDepth::Eight);
    let before = s.peak_rss();
    let addr = s.addr;
    let replies: Vec<Reply> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..4)
            .map(|_| sc.spawn(|| post(addr, "/localize", Some("image/png"), &body)))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let peak = s.peak_rss();
    eprintln!(
        "4 concurrent 40 MP PNGs, 40 MP in flight: {:?}, server peak RSS {} MB (before {} MB)",
        replies.iter().map(|r| r.status).collect::<Vec<_>>(),
        mb(peak),
        mb(before)
    );
    for r in &replies {
        assert_eq!(r.status, 200, "{}", r.text());
    }
    assert!(s.running(), "the server died");
    // One 40 MP image decoded at a time across the four requests.
    assert!(peak < before + (220 << 20), "peak RSS {} MB", mb(peak));
}
