//! Bad requests to `POST /localize` get the documented error (status, code, schema) and
//! leave the server answering; oversize bodies are refused before or while reading.

use crate::common;

use common::{http::*, server::*, spec::*};
use std::io::Write;
use std::net::TcpStream;
use std::time::Duration;

/// A PNG whose header says 100000×100000 pixels, with a valid chunk CRC.
fn huge_png() -> Vec<u8> {
    let mut bytes = Vec::new();
    image::RgbImage::new(1, 1)
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
    bytes[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    bytes[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    let mut c = 0xFFFF_FFFFu32;
    for &b in &bytes[12..29] {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    bytes[29..33].copy_from_slice(&(!c).to_be_bytes());
    bytes
}

/// name, query string, Content-Type, body, expected status, expected code.
type BadCase<'a> = (&'a str, &'a str, Option<&'a str>, Vec<u8>, u16, &'a str);

/// The bad requests, with `forms` the multipart bodies (content type, bytes) without an
/// image, with a `k` field beside the image, and with two images.
#[allow(
    clippy::too_many_lines,
    reason = "a table: one bad request per entry, each a few lines"
)]
fn bad_cases<'a>(jpeg: &[u8], forms: &'a [(String, Vec<u8>); 3]) -> Vec<BadCase<'a>> {
    let [no_image, with_k, two] = forms;
    vec![
        (
            "empty body",
            "",
            Some("image/jpeg"),
            vec![],
            400,
            "empty_body",
        ),
        (
            "random bytes",
            "",
            Some("image/jpeg"),
            random_bytes(4096),
            415,
            "unsupported_image_format",
        ),
        (
            "truncated JPEG",
            "",
            Some("image/jpeg"),
            jpeg[..jpeg.len() / 2].to_vec(),
            422,
            "corrupt_image",
        ),
        (
            "huge PNG header",
            "",
            Some("image/png"),
            huge_png(),
            413,
            "image_too_large",
        ),
        (
            "wrong content type",
            "",
            Some("text/plain"),
            jpeg.to_vec(),
            415,
            "unsupported_media_type",
        ),
        (
            "no content type",
            "",
            None,
            jpeg.to_vec(),
            415,
            "unsupported_media_type",
        ),
        (
            "k=0",
            "?k=0",
            Some("image/jpeg"),
            jpeg.to_vec(),
            400,
            "invalid_parameter",
        ),
        (
            "k=100000",
            "?k=100000",
            Some("image/jpeg"),
            jpeg.to_vec(),
            400,
            "invalid_parameter",
        ),
        (
            "k=abc",
            "?k=abc",
            Some("image/jpeg"),
            jpeg.to_vec(),
            400,
            "invalid_parameter",
        ),
        (
            "unknown parameter",
            "?top=3",
            Some("image/jpeg"),
            jpeg.to_vec(),
            400,
            "unknown_parameter",
        ),
        (
            "multipart without image",
            "",
            Some(no_image.0.as_str()),
            no_image.1.clone(),
            400,
            "missing_image",
        ),
        (
            "multipart with another part",
            "",
            Some(with_k.0.as_str()),
            with_k.1.clone(),
            400,
            "invalid_field",
        ),
        (
            "multipart with two images",
            "",
            Some(two.0.as_str()),
            two.1.clone(),
            400,
            "invalid_field",
        ),
        (
            "multipart without boundary",
            "",
            Some("multipart/form-data"),
            jpeg.to_vec(),
            400,
            "bad_multipart",
        ),
        (
            "garbage multipart",
            "",
            Some(no_image.0.as_str()),
            b"--nope\r\n\r\n".to_vec(),
            400,
            "bad_multipart",
        ),
    ]
}

#[test]
fn bad_input_gets_the_documented_error_and_the_server_keeps_answering() {
    let f = fixture();
    let addr = main_server();
    let jpeg = read(&f.db_images[0]);
    // A parameter sent as a form field is refused, not dropped (it was ignored before).
    let forms = [
        multipart(&[("photo", &jpeg)]),
        multipart(&[("k", b"3"), ("image", &jpeg)]),
        multipart(&[("image", &jpeg), ("image", &jpeg)]),
    ];
    let cases = bad_cases(&jpeg, &forms);
    for (name, query, ct, body, status, code) in cases {
        let r = post(addr, &format!("/localize{query}"), ct, &body);
        assert_eq!(
            (r.status, r.code().as_str()),
            (status, code),
            "{name}: {}",
            r.text()
        );
        assert!(!r.json()["error"]["message"].as_str().unwrap().is_empty());
        conforms("post", Some("/localize"), &r);
        assert_alive(addr);
    }
    let r = post(addr, "/localize?k=100000", Some("image/jpeg"), &jpeg);
    assert!(r.text().contains("maximum k of 100"), "{}", r.text());
    for (method, path) in [
        ("get", "/nope"),
        ("post", "/v2/localize"),
        ("get", "/localize/x"),
    ] {
        let r = if method == "get" {
            get(addr, path)
        } else {
            post(addr, path, Some("image/jpeg"), &jpeg)
        };
        assert_eq!((r.status, r.code().as_str()), (404, "not_found"), "{path}");
        conforms(method, None, &r);
        assert_alive(addr);
    }
    let r = get(addr, "/localize");
    assert_eq!((r.status, r.code().as_str()), (405, "method_not_allowed"));
    conforms("get", Some("/localize"), &r);
    let r = post(addr, "/healthz", Some("image/jpeg"), &jpeg);
    assert_eq!(r.status, 405);
    conforms("post", Some("/healthz"), &r);
    // Still answering real queries.
    localize_ok(addr, "", "image/jpeg", &jpeg);
}

#[test]
fn oversize_bodies_are_refused_before_or_while_reading() {
    let addr = main_server();
    // A declared length over the limit: refused from the header, nothing sent.
    let r = read_response(open_upload(addr, 1 << 30, b""));
    assert_eq!((r.status, r.code().as_str()), (413, "payload_too_large"));
    conforms("post", Some("/localize"), &r);
    // A chunked body has no declared length: refused once the count passes the limit.
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let n = MAX_BODY + 1;
    write!(
        s,
        "POST /localize HTTP/1.1\r\nHost: {addr}\r\nContent-Type: image/jpeg\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n{n:x}\r\n"
    )
    .unwrap();
    s.write_all(&vec![0xFF; n]).unwrap();
    s.write_all(b"\r\n0\r\n\r\n").unwrap();
    let r = read_response(s);
    assert_eq!((r.status, r.code().as_str()), (413, "payload_too_large"));
    assert_alive(addr);
}
