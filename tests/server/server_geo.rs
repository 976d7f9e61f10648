//! The geographic prior through the service: `/localize?near=LAT,LON&radius_m=R` and the
//! same on `/localize-seq` answer only database images (sequences) within R of the point,
//! ranked as the library ranks them, and bad priors get a 400.

use crate::common;

use common::{http::*, server::*, spec::*};
use vgloc::index::GeoPrior;
use vgloc::query::{open_image, Pipeline};
use vgloc::synth::Utm;

/// The point (lat, lon) of database image `i` and the prior of `radius` around it, placed
/// as the server places it.
fn around(i: usize, radius_m: f64) -> ((f64, f64), GeoPrior) {
    let tag = &fixture().db.meta.records[i].tag;
    let (lat, lon) = (tag.lat.unwrap(), tag.lon.unwrap());
    let utm = Utm::from_lat_lon(lat, lon, tag.zone.unwrap().number);
    let prior = GeoPrior {
        east: utm.easting,
        north: utm.northing,
        radius_m,
    };
    ((lat, lon), prior)
}

#[test]
fn localize_near_ranks_only_the_images_inside_the_radius() {
    let f = fixture();
    let addr = main_server();
    let pipeline = Pipeline::open(f.db.meta.pipeline.clone(), None).unwrap();
    let k = 50;
    let mut cut = false;
    for (i, radius) in [(f.db.len() / 3, 30.0), (2 * f.db.len() / 3, 90.0)] {
        let ((lat, lon), prior) = around(i, radius);
        let inside =
            f.db.meta
                .records
                .iter()
                .filter(|r| prior.contains(&r.tag))
                .count();
        assert!(inside > 0 && inside < f.db.len(), "{inside} images inside");
        for q in f.queries.iter().take(4) {
            let d = pipeline
                .describe_image(&open_image(q, u64::MAX).unwrap())
                .unwrap();
            let want: Vec<u64> = f.db.search_near(&d, k, &prior).unwrap()[0]
                .iter()
                .map(|n| n.index as u64)
                .collect();
            let query = format!("?k={k}&near={lat},{lon}&radius_m={radius}");
            let r = post(
                addr,
                &format!("/localize{query}"),
                Some("image/jpeg"),
                &read(q),
            );
            assert_eq!(r.status, 200, "{}", r.text());
            conforms("post", Some("/localize"), &r);
            let v = r.json();
            assert_eq!(ids(&v), want);
            assert_eq!(want.len(), inside.min(k));
            for c in v["candidates"].as_array().unwrap() {
                let (e, n) = (
                    c["utm_east"].as_f64().unwrap(),
                    c["utm_north"].as_f64().unwrap(),
                );
                let dist = (e - prior.east).hypot(n - prior.north);
                assert!(dist <= radius, "candidate {c} is {dist} m away");
            }
            let plain = localize_ok(addr, &format!("?k={k}"), "image/jpeg", &read(q));
            cut |= ids(&plain).len() > want.len();
        }
    }
    assert!(cut, "the prior never removed a candidate");
}

#[test]
fn bad_priors_are_refused_with_the_reason() {
    let addr = main_server();
    let body = read(&fixture().queries[0]);
    for (query, words) in [
        ("near=45.1,9.2", "needs radius_m"),
        ("radius_m=20", "needs near"),
        ("near=95,9&radius_m=20", "latitude"),
        ("near=45.1&radius_m=20", "LAT,LON"),
        ("near=45.1,9.2&radius_m=0", "positive"),
        ("near=45.1,9.2&radius_m=5&near=1,2", "more than once"),
        // Decimal degrees only, as the schema's pattern says (these were accepted before).
        ("near=4.5e1,9.2&radius_m=20", "decimal"),
        ("near=%2B45.1,9.2&radius_m=20", "decimal"),
        ("near=inf,9.2&radius_m=20", "decimal"),
        ("near=45.1,%209.2&radius_m=20", "decimal"),
        ("near=45.1%252C9.2&radius_m=20", "decimal"),
    ] {
        let r = post(
            addr,
            &format!("/localize?{query}"),
            Some("image/jpeg"),
            &body,
        );
        assert_eq!(r.status, 400, "{query}: {}", r.text());
        assert_eq!(r.code(), "invalid_parameter", "{query}");
        assert!(r.text().contains(words), "{query}: {}", r.text());
    }
    assert_alive(addr);
}

#[test]
fn localize_seq_near_keeps_only_sequences_inside_the_radius() {
    let (path, sdb) = seq_database(vgloc::sequence::SeqAggregator::Mean, 3);
    let mut cfg = test_config();
    cfg.db = Some(path);
    let addr = start(cfg);
    let n = sdb.db.len();
    let far = n - 1;
    let tag = &sdb.db.meta.records[far].tag;
    let (lat, lon) = (tag.lat.unwrap(), tag.lon.unwrap());
    let utm = Utm::from_lat_lon(lat, lon, tag.zone.unwrap().number);
    // Frames of sequence 0, prior around the last sequence's centre.
    let frames: Vec<Vec<u8>> = sdb.frames_of(0).iter().map(|r| read(&r.path)).collect();
    let fields: Vec<(&str, &[u8])> = frames.iter().map(|b| ("frame", b.as_slice())).collect();
    let (ct, body) = multipart(&fields);
    let radius = 40.0;
    let r = post(
        addr,
        &format!("/localize-seq?k=10&near={lat},{lon}&radius_m={radius}"),
        Some(&ct),
        &body,
    );
    assert_eq!(r.status, 200, "{}", r.text());
    let v = r.json();
    let got = v["candidates"].as_array().unwrap();
    assert!(!got.is_empty());
    assert!(got.iter().any(|c| c["id"] == far as u64));
    for c in got {
        let (e, no) = (
            c["utm_east"].as_f64().unwrap(),
            c["utm_north"].as_f64().unwrap(),
        );
        assert!((e - utm.easting).hypot(no - utm.northing) <= radius, "{c}");
    }
    let plain = post(addr, "/localize-seq?k=1", Some(&ct), &body).json();
    assert_eq!(
        plain["candidates"][0]["id"], 0,
        "without the prior sequence 0 wins"
    );
}

/// A prior on a database whose names carry no UTM zone cannot be placed: 409 (the request
/// is valid; this database cannot take it), as the other "not on this database" answers.
/// It was a 400, which schemathesis rightly counted as a valid request refused.
#[test]
fn a_prior_on_a_zone_less_database_is_a_conflict() {
    let f = fixture();
    let mut db = f.db.clone();
    for r in &mut db.meta.records {
        r.tag.zone = None;
    }
    let dir = f.dir.join("zone-less");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("city.vgdb");
    db.save(&path).unwrap();
    let addr = start(test_config_for(&path));
    let r = post(
        addr,
        "/localize?near=45.1,9.2&radius_m=50",
        Some("image/jpeg"),
        &read(&f.queries[0]),
    );
    assert_eq!(
        (r.status, r.code().as_str()),
        (409, "near_unplaceable"),
        "{}",
        r.text()
    );
    conforms("post", Some("/localize"), &r);
    assert_eq!(
        post(addr, "/localize", Some("image/jpeg"), &read(&f.queries[0])).status,
        200
    );
}
