//! No answer of any endpoint carries an absolute path of the server's filesystem: the
//! fixture's database records absolute image paths (it is built under the temporary
//! folder), and every route is asked, with good and bad requests, on a real server.

use crate::common;

use common::{http::*, server::*};
use std::net::SocketAddr;
use vgloc::sequence::SeqAggregator;

/// Absolute folders no answer may name: the fixture's, the temporary folder, the checkout.
fn forbidden() -> Vec<String> {
    let f = fixture();
    let mut v = vec![
        f.dir.display().to_string(),
        std::env::temp_dir().display().to_string(),
        env!("CARGO_MANIFEST_DIR").to_string(),
    ];
    v.retain(|s| s.len() > 1);
    v
}

fn check(what: &str, r: &Reply) {
    let body = String::from_utf8_lossy(&r.body);
    for bad in forbidden() {
        assert!(
            !body.contains(&bad),
            "{what} ({}) answers a server path {bad}: {body}",
            r.status
        );
        for (name, value) in &r.headers {
            assert!(!value.contains(&bad), "{what}: header {name} names {bad}");
        }
    }
}

fn auth_post(addr: SocketAddr, path: &str, ct: &str, body: &[u8]) -> Reply {
    let auth = bearer();
    post_with(
        addr,
        path,
        &[("Content-Type", ct), ("Authorization", &auth)],
        body,
    )
}

#[test]
fn no_answer_of_any_endpoint_names_a_server_path() {
    let f = fixture();
    assert!(
        f.db_images[0].is_absolute(),
        "the fixture must record absolute paths"
    );
    let db = db_copy("public-paths", None);
    let mut cfg = test_config_for(&db);
    cfg.admin.token = Some(vgloc::server::config::Secret::new(TOKEN));
    let addr = start(cfg);
    let jpeg = read(&f.queries[0]);
    let photo = read(&f.db_images[3]);

    let localize = post(addr, "/localize?k=5", Some("image/jpeg"), &photo);
    assert_eq!(localize.status, 200, "{}", localize.text());
    let top = &localize.json()["candidates"][0];
    assert_eq!(top["path"], public(&f.db_images[3]));
    check("POST /localize", &localize);
    let (ct, body) = multipart(&[("image", &jpeg)]);
    check(
        "POST /localize multipart",
        &post(addr, "/localize", Some(&ct), &body),
    );
    check(
        "POST /localize five_crops",
        &post(
            addr,
            "/localize?test_method=five_crops",
            Some("image/jpeg"),
            &jpeg,
        ),
    );
    // Bad requests: errors must not name files either.
    check(
        "not an image",
        &post(addr, "/localize", Some("image/jpeg"), &random_bytes(900)),
    );
    check(
        "truncated",
        &post(
            addr,
            "/localize",
            Some("image/jpeg"),
            &jpeg[..jpeg.len() / 2],
        ),
    );
    check(
        "text/plain",
        &post(addr, "/localize", Some("text/plain"), b"hi"),
    );
    check(
        "bad k",
        &post(addr, "/localize?k=0", Some("image/jpeg"), &jpeg),
    );
    check("unknown path", &get(addr, "/etc/passwd"));
    check("../ image", &get(addr, "/v1/images/..%2F..%2Fetc%2Fpasswd"));

    for path in [
        "/healthz",
        "/readyz",
        "/metrics",
        "/v1/info",
        "/",
        "/v1/ui",
        "/v1/positions",
    ] {
        let r = get(addr, path);
        assert_eq!(r.status, 200, "{path}: {}", r.text());
        check(path, &r);
    }
    check("GET /v1/images/0", &get(addr, "/v1/images/0"));

    let zone = zone();
    let mut parts = position("291000", "4640000", &zone);
    parts.push(Part::File("image", "x.jpg", &jpeg));
    let added = add(addr, &parts);
    assert_eq!(added.status, 201, "{}", added.text());
    check("POST /v1/images", &added);
    let other = Some("1C".to_string());
    let mut wrong = position("291000", "4640000", &other);
    wrong.push(Part::File("image", "x.jpg", &jpeg));
    check("add in another zone", &add(addr, &wrong));
    check(
        "add without token",
        &post(addr, "/v1/images", Some("image/jpeg"), &jpeg),
    );
    check(
        "add as text",
        &auth_post(addr, "/v1/images", "text/plain", b"x=1"),
    );

    let snap = auth_post(addr, "/v1/snapshot", "application/octet-stream", b"");
    assert_eq!(snap.status, 200, "{}", snap.text());
    assert_eq!(snap.json()["path"], "city.vgdb");
    check("POST /v1/snapshot", &snap);
}

#[test]
fn a_failed_snapshot_names_no_folder() {
    let db = db_copy("public-paths-snapshot", None);
    let mut cfg = test_config_for(&db);
    cfg.admin.token = Some(vgloc::server::config::Secret::new(TOKEN));
    // A "folder" that is a file: the write fails.
    cfg.admin.snapshot_path = Some(db.join("snap.vgdb"));
    let addr = start(cfg);
    let r = auth_post(addr, "/v1/snapshot", "application/octet-stream", b"");
    assert_eq!(r.status, 500, "{}", r.text());
    check("failed snapshot", &r);
}

#[test]
fn sequence_answers_name_no_server_path() {
    let (path, sdb) = seq_database(SeqAggregator::Mean, 3);
    let mut cfg = test_config();
    cfg.db = Some(path);
    let addr = start(cfg);
    let frames = sdb.frames_of(2);
    assert!(frames[0].path.is_absolute());
    let bytes: Vec<Vec<u8>> = frames.iter().map(|r| read(&r.path)).collect();
    let fields: Vec<(&str, &[u8])> = bytes.iter().map(|b| ("frame", b.as_slice())).collect();
    let (ct, body) = multipart(&fields);
    let r = post(addr, "/localize-seq?k=3", Some(&ct), &body);
    assert_eq!(r.status, 200, "{}", r.text());
    let top = &r.json()["candidates"][0];
    assert_eq!(top["centre_path"], public(&sdb.db.meta.records[2].path));
    assert_eq!(top["frames"][0]["path"], public(&frames[0].path));
    check("POST /localize-seq", &r);
    check("GET /v1/info (sequences)", &get(addr, "/v1/info"));
    let (ct, body) = multipart(&[("frame", b"not an image")]);
    check("bad frame", &post(addr, "/localize-seq", Some(&ct), &body));
}
