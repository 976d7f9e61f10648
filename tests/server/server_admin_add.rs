//! `POST /v1/images` and `POST /v1/snapshot` doing their job, through real HTTP on
//! 127.0.0.1 with the tiny model and a small synthetic city: an added image found at rank 1
//! with its geotag (Flat and HNSW, no rebuild), live counts in `/v1/info` and `/metrics`, and
//! an atomic snapshot read back with the library, also while adds run.

use crate::common;

use common::{http::*, server::*, spec::conforms};
use serde_json::Value;
use std::path::Path;
use vgloc::index::Database;

#[test]
fn an_added_image_is_found_at_rank_1_with_its_geotag() {
    let f = fixture();
    let db = db_copy("added", None);
    let addr = admin_server(&db);
    let n = f.db.len() as u64;
    let before = get(addr, "/v1/info").json();
    assert_eq!(before["database_images"], n);
    let jpeg = read(&f.queries[2]);
    let zone = zone();
    let mut parts = position("123456.5", "4567890.25", &zone);
    parts.extend([
        Part::Text("lat", "41.174868"),
        Part::Text("lon", "10.5114828"),
        Part::Text("name", "street-corner.jpg"),
        Part::File("image", "whatever.jpg", &jpeg),
    ]);
    let r = add(addr, &parts);
    assert_eq!(r.status, 201, "{}", r.text());
    let v = r.json();
    assert_eq!(v["id"], n);
    assert_eq!(v["database_images"], n + 1);
    assert_eq!(v["path"], "uploaded/street-corner.jpg");
    let hit = localize_ok(addr, "?k=3", "image/jpeg", &jpeg);
    let top = &hit["candidates"][0];
    assert_eq!(top["id"], n, "{hit}");
    assert_eq!(top["path"], "uploaded/street-corner.jpg");
    assert_eq!(top["utm_east"], 123456.5);
    assert_eq!(top["utm_north"], 4567890.25);
    assert_eq!(top["lat"], 41.174868);
    assert_eq!(top["lon"], 10.5114828);
    assert_eq!(
        top["utm_zone"],
        zone.clone().map_or(Value::Null, Value::from)
    );
    assert!(top["score"].as_f64().unwrap() > 0.999, "{top}");
    assert_eq!(hit["estimate"]["utm_north"], 4567890.25);
    // Live counts in /v1/info and /metrics.
    let after = get(addr, "/v1/info").json();
    assert_eq!(after["database_images"], n + 1);
    assert!(
        after["database_memory_bytes"].as_u64() > before["database_memory_bytes"].as_u64(),
        "{after}"
    );
    assert_eq!(metric(addr, "vgloc_database_images"), Some((n + 1) as f64));
    assert_eq!(metric(addr, "vgloc_database_images_added"), Some(1.0));
    // Without fields, the geotag comes from the @...@ file name, through the dataset parser.
    let other = read(&f.queries[3]);
    let zone_fields = match &f.db.meta.records[0].tag.zone {
        Some(z) => format!(
            "{}@{}",
            z.number,
            z.band.map_or(String::new(), String::from)
        ),
        None => "@".into(),
    };
    let file = format!("@500500.5@600.25@{zone_fields}@@@extra@.jpg");
    let r = add(addr, &[Part::File("image", &file, &other)]);
    assert_eq!(r.status, 201, "{}", r.text());
    assert_eq!(r.json()["id"], n + 1);
    assert_eq!(r.json()["path"], format!("uploaded/{file}"));
    let hit = localize_ok(addr, "?k=1", "image/jpeg", &other);
    assert_eq!(hit["candidates"][0]["id"], n + 1);
    assert_eq!(hit["candidates"][0]["utm_east"], 500500.5);
    assert_eq!(images(addr), n + 2);
}

#[test]
fn an_hnsw_database_takes_new_images_without_a_rebuild() {
    let f = fixture();
    let db = db_copy("hnsw", Some("HNSW8"));
    let addr = admin_server(&db);
    assert_eq!(get(addr, "/v1/info").json()["index_type"], "HNSW8");
    let zone = zone();
    let n = f.db.len() as u64;
    for (i, q) in f.queries.iter().take(3).enumerate() {
        let jpeg = read(q);
        let east = format!("{}", 500_100 + i);
        let mut parts = position(&east, "4000005", &zone);
        parts.push(Part::File("image", "x.jpg", &jpeg));
        let r = add(addr, &parts);
        assert_eq!(r.status, 201, "{}", r.text());
        assert_eq!(r.json()["path"], format!("uploaded/{}.jpg", n + i as u64));
        let hit = localize_ok(addr, "?k=1", "image/jpeg", &jpeg);
        assert_eq!(hit["candidates"][0]["id"], n + i as u64, "{hit}");
    }
}

#[test]
fn a_snapshot_atomically_replaces_the_database_file() {
    let f = fixture();
    let db_path = db_copy("snapshot", None);
    let addr = admin_server(&db_path);
    let n = f.db.len();
    let jpeg = read(&f.queries[5]);
    let zone = zone();
    let mut parts = position("500777", "4000888", &zone);
    parts.extend([
        Part::Text("name", "snap.jpg"),
        Part::File("image", "a.jpg", &jpeg),
    ]);
    assert_eq!(add(addr, &parts).status, 201);
    let auth = bearer();
    let r = post_with(addr, "/v1/snapshot", &[("Authorization", &auth)], b"");
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("post", Some("/v1/snapshot"), &r);
    let v = r.json();
    assert_eq!(v["path"], "city.vgdb");
    assert_eq!(v["images"], n + 1);
    assert_eq!(v["bytes"], std::fs::metadata(&db_path).unwrap().len());
    let saved = Database::load(&db_path).unwrap();
    assert_eq!(saved.len(), n + 1);
    let rec = &saved.meta.records[n];
    assert_eq!(rec.path, Path::new("uploaded/snap.jpg"));
    assert_eq!((rec.tag.east, rec.tag.north), (500777.0, 4000888.0));
    // The saved index holds the new vector, not only its record.
    let pipeline = vgloc::query::Pipeline::open(saved.meta.pipeline.clone(), None).unwrap();
    let img = vgloc::query::decode_image(&jpeg, u64::MAX).unwrap();
    let d = pipeline.describe_image(&img).unwrap();
    assert_eq!(saved.search(&d, 1).unwrap()[0][0].index, n);
    let leftovers: Vec<String> = std::fs::read_dir(db_path.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|name| name != "city.vgdb")
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    // Adds while snapshots run: every snapshot is a whole, valid file.
    let workers: Vec<_> = (0..3)
        .map(|i| {
            let jpeg = read(&f.queries[i]);
            let zone = zone.clone();
            std::thread::spawn(move || {
                let east = format!("{}", 500_000 + 10 * i);
                let mut parts = position(&east, "4000001", &zone);
                parts.push(Part::File("image", "c.jpg", &jpeg));
                add(addr, &parts).status
            })
        })
        .collect();
    for _ in 0..3 {
        let r = post_with(addr, "/v1/snapshot", &[("Authorization", &auth)], b"");
        assert_eq!(r.status, 200, "{}", r.text());
        let len = Database::load(&db_path).unwrap().len();
        assert!((n + 1..=n + 4).contains(&len), "{len}");
    }
    for w in workers {
        assert_eq!(w.join().unwrap(), 201);
    }
    let r = post_with(addr, "/v1/snapshot", &[("Authorization", &auth)], b"");
    assert_eq!(r.json()["images"], n + 4);
    assert_eq!(Database::load(&db_path).unwrap().len(), n + 4);
}
