//! The web page's routes through real HTTP on 127.0.0.1: the embedded page and assets,
//! `/v1/ui`, `/v1/positions`, and `/v1/images/{id}`, which must serve only the files of the
//! database's own rows and be off by default. (The page itself is driven in a real browser
//! by `.ci/checks.d/60-browser.sh`.)

use crate::common;

use common::{http::*, server::*, spec::conforms};
use std::io::Write;
use std::net::{SocketAddr, TcpStream};
use std::sync::OnceLock;

/// A server over the fixture with `[ui] serve_images = true`.
fn images_server() -> SocketAddr {
    static S: OnceLock<SocketAddr> = OnceLock::new();
    *S.get_or_init(|| {
        let mut cfg = test_config();
        cfg.ui.serve_images = true;
        start(cfg)
    })
}

/// `GET path` sent byte for byte (no client-side `..` normalization), answer read whole.
fn raw_get(addr: SocketAddr, path: &str) -> Reply {
    let mut s = TcpStream::connect(addr).unwrap();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    read_response(s)
}

#[test]
fn the_page_and_its_assets_are_embedded() {
    let addr = main_server();
    let r = get(addr, "/");
    assert_eq!(r.status, 200);
    conforms("get", Some("/"), &r);
    assert!(r.content_type.starts_with("text/html"));
    let html = r.text();
    let csp = r.header("content-security-policy").unwrap();
    assert!(csp.contains("default-src 'self'"), "{csp}");
    assert!(csp.contains("connect-src 'self'"), "{csp}");
    // Every script and stylesheet the page loads comes from this server and answers.
    let mut loaded = 0;
    for attr in ["src=\"", "href=\""] {
        for piece in html.split(attr).skip(1) {
            let url = piece.split('"').next().unwrap();
            if url.starts_with("data:") {
                continue; // inline (the empty favicon)
            }
            assert!(url.starts_with('/'), "the page loads {url} from elsewhere");
            let a = get(addr, url);
            assert_eq!(a.status, 200, "{url}: {}", a.text());
            conforms("get", Some("/ui/{asset}"), &a);
            assert!(!a.body.is_empty());
            loaded += 1;
        }
    }
    assert!(loaded >= 7, "{loaded} assets");
    let lic = get(addr, "/ui/LICENSE-leaflet.txt");
    assert!(lic.text().contains("Volodymyr Agafonkin"));
    let missing = get(addr, "/ui/../Cargo.toml");
    assert_eq!(missing.status, 404);
    let missing = get(addr, "/ui/nope.js");
    assert_eq!((missing.status, missing.code()), (404, "not_found".into()));
    assert!(missing.json()["error"]["message"]
        .as_str()
        .unwrap()
        .contains("app.js"));
    conforms("get", Some("/ui/{asset}"), &missing);
}

#[test]
fn positions_list_every_row_in_order() {
    let f = fixture();
    let r = get(main_server(), "/v1/positions");
    assert_eq!(r.status, 200);
    conforms("get", Some("/v1/positions"), &r);
    let v = r.json();
    assert_eq!(v["total"], f.db.len());
    assert_eq!(v["stride"], 1);
    assert_eq!(v["utm_zone"].as_str().map(str::to_string), zone());
    let east = v["east"].as_array().unwrap();
    let north = v["north"].as_array().unwrap();
    assert_eq!(east.len(), f.db.len());
    for (i, rec) in f.db.meta.records.iter().enumerate() {
        assert_eq!(east[i].as_f64().unwrap(), rec.tag.east, "row {i}");
        assert_eq!(north[i].as_f64().unwrap(), rec.tag.north, "row {i}");
    }
}

#[test]
fn ui_settings_default_to_no_images_and_no_tiles() {
    let r = get(main_server(), "/v1/ui");
    assert_eq!(r.status, 200);
    conforms("get", Some("/v1/ui"), &r);
    let v = r.json();
    assert_eq!(v["serve_images"], false);
    assert!(v["tile_url"].is_null());
    assert!(v["test_methods"]
        .as_array()
        .unwrap()
        .contains(&"majority_voting".into()));
    assert_eq!(get(images_server(), "/v1/ui").json()["serve_images"], true);
}

#[test]
fn images_are_off_by_default() {
    let addr = main_server();
    for path in [
        "/v1/images/0",
        "/v1/images/0?max_side=64",
        "/v1/images/..",
        "/v1/images/x",
    ] {
        let r = get(addr, path);
        assert_eq!(
            (r.status, r.code()),
            (403, "images_disabled".into()),
            "{path}"
        );
        assert!(r.json()["error"]["message"]
            .as_str()
            .unwrap()
            .contains("serve_images"));
        conforms("get", Some("/v1/images/{id}"), &r);
    }
}

#[test]
fn a_row_answers_its_own_file_and_a_bounded_thumbnail() {
    let f = fixture();
    let addr = images_server();
    let last = f.db.len() - 1;
    for row in [0, last] {
        let r = get(addr, &format!("/v1/images/{row}"));
        assert_eq!(r.status, 200, "{}", r.text());
        conforms("get", Some("/v1/images/{id}"), &r);
        assert_eq!(r.content_type, "image/jpeg");
        assert_eq!(r.body, read(&f.db_images[row]), "row {row}");
    }
    let full = image::load_from_memory(&read(&f.db_images[0])).unwrap();
    for (side, want) in [(32u32, 32u32), (4096 / 4, full.width().max(full.height()))] {
        let r = get(addr, &format!("/v1/images/0?max_side={side}"));
        assert_eq!(r.status, 200, "{}", r.text());
        conforms("get", Some("/v1/images/{id}"), &r);
        let t = image::load_from_memory(&r.body).unwrap();
        assert_eq!(t.width().max(t.height()), want, "max_side={side}");
        // The aspect ratio is kept (within a pixel of rounding).
        let (fw, fh) = (full.width() as f64, full.height() as f64);
        let expected_h = t.width() as f64 * fh / fw;
        assert!((t.height() as f64 - expected_h).abs() <= 1.0);
    }
    for q in [
        "max_side=0",
        "max_side=1025",
        "max_side=big",
        "size=3",
        "max_side=2&max_side=3",
    ] {
        let r = get(addr, &format!("/v1/images/0?{q}"));
        assert_eq!(r.status, 400, "{q}: {}", r.text());
        conforms("get", Some("/v1/images/{id}"), &r);
    }
}

#[test]
fn nothing_but_a_row_is_ever_served() {
    let f = fixture();
    let addr = images_server();
    let n = f.db.len();
    let secret = std::fs::canonicalize("Cargo.toml").unwrap();
    let abs = secret.display().to_string();
    let enc: String = abs.replace('/', "%2F");
    let row0 = f.db_images[0].display().to_string();
    let paths = [
        format!("/v1/images/{n}"),
        format!("/v1/images/{}", n + 1000),
        "/v1/images/18446744073709551616".into(),
        "/v1/images/-1".into(),
        "/v1/images/1.0".into(),
        "/v1/images/0x1".into(),
        "/v1/images/%20%31".into(),
        "/v1/images/abc".into(),
        "/v1/images/..".into(),
        "/v1/images/%2e%2e".into(),
        "/v1/images/..%2F..%2FCargo.toml".into(),
        format!("/v1/images/{enc}"),
        format!("/v1/images/{}", row0.replace('/', "%2F")),
        format!("/v1/images/{abs}"),
        format!("/v1/images/{row0}"),
        "/v1/images/../../Cargo.toml".into(),
        "/v1/images/0/../../Cargo.toml".into(),
        "/v1/images/0%00".into(),
    ];
    for p in &paths {
        let r = raw_get(addr, p);
        assert_eq!(r.status, 404, "{p}: {}", r.text());
        assert!(r.content_type.starts_with("application/json"), "{p}");
        assert!(
            ["image_not_found", "not_found"].contains(&r.code().as_str()),
            "{p}: {}",
            r.text()
        );
        let route = (r.code() == "image_not_found").then_some("/v1/images/{id}");
        conforms("get", route, &r);
        assert!(!r.text().contains("[package]"), "{p} leaked Cargo.toml");
    }
    let r = get(addr, &format!("/v1/images/{n}"));
    assert!(r.json()["error"]["message"]
        .as_str()
        .unwrap()
        .contains(&format!("0 to {}", n - 1)));
}

#[test]
fn a_row_whose_file_is_gone_is_404_and_the_server_lives() {
    let f = fixture();
    // A database copy whose first image moved away: its row is still there, its file not.
    let dir = common::fresh_dir(f.dir.join("moved-images"));
    let mut db = f.db.clone();
    let gone = dir.join("gone.jpg");
    db.meta.records[0].path = gone.clone();
    let text = dir.join("not-an-image.jpg");
    std::fs::write(&text, b"just text, not a picture").unwrap();
    db.meta.records[1].path = text;
    // A relative path is found next to the database file.
    std::fs::copy(&f.db_images[2], dir.join("beside.jpg")).unwrap();
    db.meta.records[2].path = "beside.jpg".into();
    let path = dir.join("moved.vgdb");
    db.save(&path).unwrap();
    let mut cfg = test_config_for(&path);
    cfg.ui.serve_images = true;
    let addr = start(cfg);
    for (row, needle) in [(0, "cannot be read"), (1, "not a JPEG, PNG or WebP")] {
        let r = get(addr, &format!("/v1/images/{row}"));
        assert_eq!(
            (r.status, r.code()),
            (404, "image_not_found".into()),
            "{row}"
        );
        assert!(r.text().contains(needle), "{row}: {}", r.text());
        conforms("get", Some("/v1/images/{id}"), &r);
    }
    let r = get(addr, "/v1/images/2?max_side=16");
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(get(addr, "/v1/images/2").body, read(&f.db_images[2]));
    assert_alive(addr);
}
