//! Requests written by an attacker against the real `vgloc serve` binary (a child process:
//! a request that aborts the server fails its test instead of ending the test run).

use crate::common;

use common::child::ChildServer;
use common::{http::*, server::*, spec::*};
use std::net::SocketAddr;
use vgloc::query::decode::MAX_IMAGE_SIDE;
use vgloc::sequence::SeqAggregator;

/// A greyscale PNG of `w` × `h` black pixels (a 40,000,000 × 1 one is about 40 KB).
fn flat_png(w: u32, h: u32) -> Vec<u8> {
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    use image::ImageEncoder;
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Default, FilterType::NoFilter)
        .write_image(
            &vec![0; (w * h) as usize],
            w,
            h,
            image::ExtendedColorType::L8,
        )
        .unwrap();
    out
}

fn assert_refused(r: &Reply, route: &str, what: &str) {
    assert!(
        (r.status, r.code().as_str()) == (413, "image_too_large"),
        "{what}: {}",
        r.text()
    );
    assert!(r.text().contains("16384"), "{what}: {}", r.text());
    conforms("post", Some(route), r);
}

fn alive(s: &mut ChildServer) {
    assert!(s.running(), "the server died");
    assert_alive(s.addr);
}

/// `POST /localize` of `body` as PNG with `query`.
fn localize(addr: SocketAddr, query: &str, body: &[u8]) -> Reply {
    post(addr, &format!("/localize{query}"), Some("image/png"), body)
}

#[test]
fn a_40_megapixel_by_1_png_is_refused_on_every_route_and_the_server_lives() {
    let f = fixture();
    let png = flat_png(40_000_000, 1);
    assert!(png.len() < 1 << 20, "{} bytes", png.len());
    let env = [
        ("VGLOC_MAX_BODY_BYTES", "2000000"),
        ("VGLOC_ADMIN_TOKEN", TOKEN),
        ("VGLOC_MAX_CONCURRENT", "1"),
    ];
    let db = db_copy("elongated", None);
    let mut s = ChildServer::start(&db, &env, &f.dir.join("elongated.log"));
    for method in vgloc::query::test_time::TestMethod::ALL {
        let r = localize(s.addr, &format!("?test_method={method}"), &png);
        assert_refused(&r, "/localize", method.name());
        alive(&mut s);
    }
    // 1 × 40,000,000 too, and a side just over the limit.
    for (w, h) in [(1, 40_000_000), (MAX_IMAGE_SIDE + 1, 10)] {
        let body = flat_png(w, h);
        assert!(body.len() < 2_000_000, "{w}×{h}: {} bytes", body.len());
        let r = localize(s.addr, "", &body);
        assert_refused(&r, "/localize", &format!("{w}×{h}"));
    }
    let auth = bearer();
    let (ct, body) = form(&[Part::File("image", "@500000@0@33@T@.png", &png)]);
    let r = post_with(
        s.addr,
        "/v1/images",
        &[("Content-Type", &ct), ("Authorization", &auth)],
        &body,
    );
    assert_refused(&r, "/v1/images", "add");
    alive(&mut s);
    assert_eq!(images(s.addr), f.db.len() as u64, "nothing was added");
    // Refused from the header: nothing was decoded (the fixture's server idles near 50 MB).
    let peak = s.peak_rss();
    eprintln!("40M×1 PNG: server peak RSS {} MB", peak >> 20);
    assert!(peak < 256 << 20, "peak RSS {} MB", peak >> 20);
    drop(s);

    let (seq_db, _) = seq_database(SeqAggregator::Mean, 3);
    let mut s = ChildServer::start(&seq_db, &env, &f.dir.join("elongated-seq.log"));
    let small = flat_png(128, 96);
    let (ct, body) = multipart(&[("frame", &small), ("frame", &png), ("frame", &small)]);
    let r = post(s.addr, "/localize-seq", Some(&ct), &body);
    assert_refused(&r, "/localize-seq", "sequence");
    let r = localize(s.addr, "", &png);
    assert_refused(&r, "/localize", "one-frame sequence");
    alive(&mut s);
}

#[test]
fn a_jpeg_whose_header_lies_about_its_size_gets_422_and_costs_no_memory() {
    let f = fixture();
    let mut lying = read(&f.queries[0]);
    // The SOF0 frame header (FFC0, length, precision, height, width) now says 6000 × 6666.
    let sof = lying.windows(2).position(|w| w == [0xFF, 0xC0]).unwrap();
    lying[sof + 5..sof + 7].copy_from_slice(&6666u16.to_be_bytes());
    lying[sof + 7..sof + 9].copy_from_slice(&6000u16.to_be_bytes());
    let mut s = ChildServer::start(&f.db_path, &[], &f.dir.join("lying.log"));
    let r = post(s.addr, "/localize", Some("image/jpeg"), &lying);
    assert_eq!(
        (r.status, r.code().as_str()),
        (422, "corrupt_image"),
        "{}",
        r.text()
    );
    assert!(r.text().contains("lies"), "{}", r.text());
    conforms("post", Some("/localize"), &r);
    alive(&mut s);
    let peak = s.peak_rss();
    eprintln!("lying JPEG: server peak RSS {} MB", peak >> 20);
    assert!(peak < 256 << 20, "peak RSS {} MB", peak >> 20);
}
