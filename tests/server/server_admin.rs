//! The admin endpoints `POST /v1/images` and `POST /v1/snapshot`, through real HTTP on
//! 127.0.0.1 with the tiny model and a small synthetic city: bearer-token checks, refused
//! uploads that leave the database as it was, and sequence databases (409). Successful adds
//! and snapshots: `tests/server/server_admin_add.rs`.

use crate::common;

use common::{http::*, server::*, spec::conforms};
use std::path::PathBuf;
use vgloc::index::Database;

#[test]
fn admin_endpoints_need_the_right_token() {
    let f = fixture();
    let jpeg = read(&f.queries[0]);
    let zone = zone();
    let mut parts = position("501000", "4002000", &zone);
    parts.push(Part::File("image", "q.jpg", &jpeg));
    let (ct, body) = form(&parts);
    // No token configured: 403 on both endpoints, whatever the header.
    let off = start(test_config());
    for path in ["/v1/images", "/v1/snapshot"] {
        let auth = bearer();
        let r = post_with(
            off,
            path,
            &[("Content-Type", &ct), ("Authorization", &auth)],
            &body,
        );
        assert_eq!(
            (r.status, r.code().as_str()),
            (403, "admin_disabled"),
            "{}",
            r.text()
        );
        assert!(
            r.text().contains("configure an admin token"),
            "{}",
            r.text()
        );
        conforms("post", Some(path), &r);
    }
    let db = db_copy("auth", None);
    let addr = admin_server(&db);
    let n = images(addr);
    for path in ["/v1/images", "/v1/snapshot"] {
        for auth in [
            None,
            Some("Bearer wrong-token"),
            Some("Bearer"),
            Some("Basic czNjcmV0"),
            Some(&format!("Bearer {TOKEN}x")[..]),
        ] {
            let mut h = vec![("Content-Type", ct.as_str())];
            if let Some(a) = auth {
                h.push(("Authorization", a));
            }
            let r = post_with(addr, path, &h, &body);
            assert_eq!(
                (r.status, r.code().as_str()),
                (401, "unauthorized"),
                "{auth:?}"
            );
            assert!(
                r.header("www-authenticate")
                    .is_some_and(|v| v.starts_with("Bearer")),
                "{:?}",
                r.headers
            );
            assert!(!r.text().contains(TOKEN));
            conforms("post", Some(path), &r);
        }
    }
    assert_eq!(images(addr), n, "refused requests add nothing");
    let r = add(addr, &parts);
    assert_eq!(r.status, 201, "{}", r.text());
}

#[test]
fn bad_uploads_are_refused_and_change_nothing() {
    let f = fixture();
    let db = db_copy("bad", None);
    let addr = admin_server(&db);
    let n = images(addr);
    let jpeg = read(&f.queries[1]);
    let truncated = &jpeg[..jpeg.len() / 3];
    let zone = zone();
    let z = zone.clone().unwrap_or_default();
    let cases = bad_forms(&jpeg, truncated, &z);
    for (parts, status, code, needle) in &cases {
        let r = add(addr, parts);
        assert_eq!(
            (r.status, r.code().as_str()),
            (*status, *code),
            "{}",
            r.text()
        );
        assert!(r.text().contains(needle), "{}", r.text());
        assert_eq!(images(addr), n, "{code}: the database changed");
    }
    // Not a form.
    let auth = bearer();
    let r = post_with(
        addr,
        "/v1/images",
        &[("Content-Type", "image/jpeg"), ("Authorization", &auth)],
        &jpeg,
    );
    assert_eq!(
        (r.status, r.code().as_str()),
        (415, "unsupported_media_type")
    );
    conforms("post", Some("/v1/images"), &r);
    let r = post_with(
        addr,
        "/v1/snapshot?force=1",
        &[("Authorization", &auth)],
        b"",
    );
    assert_eq!((r.status, r.code().as_str()), (400, "unknown_parameter"));
    conforms("post", Some("/v1/snapshot"), &r);
    assert_eq!(images(addr), n);
    assert_eq!(
        Database::load(&db).unwrap().len() as u64,
        n,
        "nothing was written"
    );
}

/// A `mean` sequence database (F = 3) over the fixture's city.
fn mean_seq_db() -> PathBuf {
    seq_database(vgloc::sequence::SeqAggregator::Mean, 3).0
}

#[test]
fn a_sequence_database_refuses_adds_snapshots_and_crop_methods() {
    let f = fixture();
    let path = mean_seq_db();
    let addr = admin_server(&path);
    let n = images(addr);
    let jpeg = read(&f.queries[0]);
    let zone = zone();
    let mut parts = position("500001", "4000002", &zone);
    parts.push(Part::File("image", "a.jpg", &jpeg));
    let r = add(addr, &parts);
    assert_eq!(
        (r.status, r.code().as_str()),
        (409, "sequence_database"),
        "{}",
        r.text()
    );
    assert!(r.text().contains("not supported"), "{}", r.text());
    let auth = bearer();
    let r = post_with(addr, "/v1/snapshot", &[("Authorization", &auth)], b"");
    assert_eq!((r.status, r.code().as_str()), (409, "sequence_database"));
    conforms("post", Some("/v1/snapshot"), &r);
    let r = post(
        addr,
        "/localize?test_method=five_crops",
        Some("image/jpeg"),
        &jpeg,
    );
    assert_eq!(
        (r.status, r.code().as_str()),
        (409, "test_method_unsupported")
    );
    conforms("post", Some("/localize"), &r);
    let v = localize_ok(addr, "?test_method=hard_resize&k=2", "image/jpeg", &jpeg);
    assert_eq!(v["test_method"], "hard_resize");
    assert_eq!(images(addr), n);
}

/// `name` is limited to 200 characters, as the schema's pattern counts them (it was 200
/// bytes, so 150 two-byte letters were refused although the schema allowed them).
#[test]
fn names_are_limited_in_characters() {
    let jpeg = read(&fixture().queries[0]);
    let addr = admin_server(&db_copy("name-length", None));
    let zone = zone();
    for (letters, status) in [(150, 201), (200, 201), (201, 400)] {
        let name = "é".repeat(letters);
        let mut parts = position("501000", "4002000", &zone);
        parts.push(Part::Text("name", &name));
        parts.push(Part::File("image", "q.jpg", &jpeg));
        let r = add(addr, &parts);
        assert_eq!(r.status, status, "{letters} letters: {}", r.text());
        if status == 201 {
            assert_eq!(r.json()["path"], format!("uploaded/{name}"));
        } else {
            assert!(r.text().contains("200 characters"), "{}", r.text());
        }
    }
}

/// Positions no database should hold are 422 `invalid_geotag` naming the field and the
/// rule, whatever the way in (fields or the file-name convention); a zone-less image is a
/// conflict with this zoned database; lat/lon alone land in the database's zone. Before the
/// rules, the first three rows were stored (201).
#[test]
fn impossible_geotags_are_refused_on_the_form() {
    let f = fixture();
    let db = db_copy("geotag-rules", None);
    let addr = admin_server(&db);
    let n = images(addr);
    let jpeg = read(&f.queries[3]);
    let z = zone().expect("the fixture city has a zone");
    let known = &f.db.meta.records[0].tag;
    let (east, north) = (known.east.to_string(), known.north.to_string());
    let (lat, lon) = (
        known.lat.unwrap().to_string(),
        known.lon.unwrap().to_string(),
    );
    let cases = impossible_geotags(&east, &north, &z);
    for (mut parts, status, code, needle) in cases {
        let file = if parts.is_empty() {
            "@1@2@33@T@@@.jpg"
        } else {
            "a.jpg"
        };
        parts.push(Part::File("image", file, &jpeg));
        let r = add(addr, &parts);
        assert_eq!(
            (r.status, r.code().as_str()),
            (status, code),
            "{}",
            r.text()
        );
        assert!(r.text().contains(needle), "{needle:?} in {}", r.text());
        assert_eq!(images(addr), n, "{code}: the database changed");
    }
    // lat/lon alone: converted into the database's zone, at the known image's position.
    let r = add(
        addr,
        &[
            Part::Text("lat", &lat),
            Part::Text("lon", &lon),
            Part::File("image", "a.jpg", &jpeg),
        ],
    );
    assert_eq!(r.status, 201, "{}", r.text());
    let v = r.json();
    assert_eq!(v["utm_zone"], z.as_str());
    let (e, nn) = (
        v["utm_east"].as_f64().unwrap(),
        v["utm_north"].as_f64().unwrap(),
    );
    assert!((e - known.east).hypot(nn - known.north) < 0.5, "{v}");
    assert_eq!(images(addr), n + 1);
}

/// A refused upload: its form, and the status, error code and a phrase of the answer.
type Case<'a> = (Vec<Part<'a>>, u16, &'static str, &'static str);

/// Forms that must be refused: missing or broken positions, unsafe names, unknown fields,
/// no image, the wrong zone, a truncated JPEG, not an image.
#[allow(
    clippy::too_many_lines,
    reason = "a table: one refused form per entry, each a few lines"
)]
fn bad_forms<'a>(jpeg: &'a [u8], truncated: &'a [u8], z: &'a str) -> Vec<Case<'a>> {
    vec![
        (
            vec![Part::File("image", "plain.jpg", jpeg)],
            400,
            "invalid_field",
            "no position",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::File("image", "a.jpg", jpeg),
            ],
            400,
            "invalid_field",
            "both required",
        ),
        (
            vec![
                Part::Text("utm_east", "NaN"),
                Part::Text("utm_north", "4000005"),
                Part::Text("utm_zone", z),
                Part::File("image", "a.jpg", jpeg),
            ],
            422,
            "invalid_geotag",
            "finite",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::Text("utm_north", "inf"),
                Part::File("image", "a.jpg", jpeg),
            ],
            422,
            "invalid_geotag",
            "finite",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::Text("utm_north", "4000005"),
                Part::Text("utm_zone", z),
                Part::Text("name", "../../etc/passwd"),
                Part::File("image", "a.jpg", jpeg),
            ],
            400,
            "invalid_field",
            "path separator",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::Text("utm_north", "4000005"),
                Part::Text("utm_zone", z),
                Part::Text("name", "."),
                Part::File("image", "a.jpg", jpeg),
            ],
            400,
            "invalid_field",
            "only dots",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::Text("utm_north", "4000005"),
                Part::Text("utm_zone", z),
                Part::Text("name", "a\u{1}b.jpg"),
                Part::File("image", "a.jpg", jpeg),
            ],
            400,
            "invalid_field",
            "control",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::Text("utm_north", "4000005"),
                Part::Text("utm_zone", z),
                Part::Text("colour", "red"),
                Part::File("image", "a.jpg", jpeg),
            ],
            400,
            "invalid_field",
            "unknown field",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::Text("utm_north", "4000005"),
                Part::Text("utm_zone", z),
            ],
            400,
            "missing_image",
            "image",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::Text("utm_north", "4000005"),
                Part::Text("utm_zone", "1"),
                Part::File("image", "a.jpg", jpeg),
            ],
            409,
            "zone_mismatch",
            "zone",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::Text("utm_north", "4000005"),
                Part::Text("utm_zone", z),
                Part::File("image", "a.jpg", truncated),
            ],
            422,
            "corrupt_image",
            "",
        ),
        (
            vec![
                Part::Text("utm_east", "500005"),
                Part::Text("utm_north", "4000005"),
                Part::Text("utm_zone", z),
                Part::File("image", "a.jpg", b"not an image at all"),
            ],
            415,
            "unsupported_image_format",
            "",
        ),
    ]
}

/// Positions no database should hold, and a zone-less one for this zoned database (the
/// empty form is filled from the file name `@1@2@33@T@@@.jpg`).
fn impossible_geotags<'a>(east: &'a str, north: &'a str, z: &'a str) -> Vec<Case<'a>> {
    vec![
        (
            vec![
                Part::Text("utm_east", "-6.01e16"),
                Part::Text("utm_north", "1.7976931348623157e308"),
                Part::Text("lat", "1.4e-45"),
                Part::Text("lon", "37.5"),
            ],
            422,
            "invalid_geotag",
            "utm_east = -60100000000000000: a zone-less easting",
        ),
        (
            vec![
                Part::Text("utm_east", east),
                Part::Text("utm_north", north),
                Part::Text("utm_zone", ""),
            ],
            422,
            "invalid_geotag",
            "utm_zone = \\\"\\\": must look like 33T",
        ),
        (
            vec![
                Part::Text("utm_east", east),
                Part::Text("utm_north", north),
                Part::Text("utm_zone", z),
                Part::Text("lat", "0"),
                Part::Text("lon", "0"),
            ],
            422,
            "invalid_geotag",
            "must agree within 25 m",
        ),
        (
            vec![
                Part::Text("utm_east", "50000"),
                Part::Text("utm_north", north),
                Part::Text("utm_zone", z),
            ],
            422,
            "invalid_geotag",
            "utm_east = 50000: a UTM easting lies in 100000..=900000",
        ),
        (
            vec![
                Part::Text("utm_east", east),
                Part::Text("utm_north", "-5"),
                Part::Text("utm_zone", z),
            ],
            422,
            "invalid_geotag",
            "utm_north = -5",
        ),
        (
            vec![Part::Text("lat", "84.5"), Part::Text("lon", "12")],
            422,
            "invalid_geotag",
            "lat = 84.5: a latitude where UTM applies",
        ),
        (
            vec![],
            422,
            "invalid_geotag",
            "the name's geotag: utm_east = 1",
        ),
        (
            vec![Part::Text("utm_east", east), Part::Text("utm_north", north)],
            409,
            "zone_mismatch",
            "no zone",
        ),
    ]
}
