//! The Milvus backend against a real Milvus Standalone (`VGLOC_TEST_MILVUS=HOST:PORT`; CI
//! and `deploy/milvus-netns.sh` start one in a private network namespace). Without it every
//! test here prints why it skips and passes.
//!
//! The fixture's database (the synthetic city, tiny model, GeM) and the corridor (real
//! images in `../shared`) are pushed into collections: FLAT gives the rankings and the
//! Recall@N of the file, HNSW a Recall@N within 1 point; the geographic prior holds; `vgloc
//! serve` replicas on 127.0.0.1 see each other's adds; bad collections fail at start-up
//! with the reason. `tests/milvus/milvus_recovery.rs` kills replicas and stops Milvus.

use crate::common;

use common::{http::*, milvus::*, server::*};
use std::path::Path;
use std::time::{Duration, Instant};
use vgloc::aggregate::{AggregatorKind, AggregatorSpec};
use vgloc::dataset::{load_images, GeoTag, ImageRecord, LoadOptions, Role};
use vgloc::index::{
    open_store, push_to, Database, DbMeta, GeoPrior, IndexOptions, PipelineBlob, SearchParams,
};
use vgloc::query::build::build_database;
use vgloc::query::{open_image, Pipeline};
use vgloc::server::service::Service;

fn descriptor(q: &Path) -> Vec<f32> {
    let pipeline = Pipeline::open(fixture().db.meta.pipeline.clone(), None).unwrap();
    pipeline
        .describe_image(&open_image(q, u64::MAX).unwrap())
        .unwrap()
}

#[test]
fn flat_in_milvus_ranks_as_the_file_and_the_prior_holds() {
    let Some(addr) = milvus() else { return };
    let _turn = shared_turn();
    let f = fixture();
    let (_, store) = pushed(&addr, "vgloc_t_flat", Some("Flat"));
    assert_eq!(store.count().unwrap(), f.db.len());
    assert_eq!(store.facts().dim, f.db.meta.dim);
    assert_eq!(store.facts().pipeline.json(), f.db.meta.pipeline.json());
    let params = SearchParams::default();
    let k = 20;
    for q in f.queries.iter().take(8) {
        let d = descriptor(q);
        let got: Vec<(u64, f32)> = store.search(&d, k, &params, None).unwrap()[0]
            .iter()
            .map(|h| (h.id, h.score))
            .collect();
        let want: Vec<(u64, f32)> = f.db.search(&d, k).unwrap()[0]
            .iter()
            .map(|n| (n.index as u64, n.score))
            .collect();
        assert!(same_ranking(&got, &want), "{got:?}\n{want:?}");
        // The prior: the square filtered in Milvus, the circle here.
        let c = &f.db.meta.records[f.db.len() / 2].tag;
        let prior = GeoPrior {
            east: c.east,
            north: c.north,
            radius_m: 60.0,
        };
        let hits = &store.search(&d, k, &params, Some(&prior)).unwrap()[0];
        let near: Vec<(u64, f32)> = hits.iter().map(|h| (h.id, h.score)).collect();
        let want: Vec<(u64, f32)> = f.db.search_near(&d, k, &prior).unwrap()[0]
            .iter()
            .map(|n| (n.index as u64, n.score))
            .collect();
        assert!(same_ranking(&near, &want), "{near:?}\n{want:?}");
        assert!(hits.iter().all(|h| prior.contains(&h.record.tag)));
        for h in hits {
            assert_eq!(h.record, f.db.meta.records[h.id as usize]);
        }
    }
    // Every record comes back, in id order.
    let all = store.all_records().unwrap();
    assert_eq!(all.len(), f.db.len());
    assert!(all
        .iter()
        .enumerate()
        .all(|(i, (id, r))| *id == i as u64 && *r == f.db.meta.records[i]));
}

/// Recall@1/5/10 in RAM and through Milvus: equal for FLAT, within 1 point for HNSW16.
fn check_recalls(addr: &str, name: &str, db: &Database, queries: &[ImageRecord]) {
    let (file, engine) =
        recalls_in_ram_and_in_milvus(addr, &format!("{name}_flat"), db, queries, "Flat");
    eprintln!("{name} Flat: R@1/5/10 in RAM {file:?}, through Milvus {engine:?}");
    assert_eq!(
        engine, file,
        "FLAT Recall@1/5/10 through Milvus vs the file"
    );
    let (file, engine) =
        recalls_in_ram_and_in_milvus(addr, &format!("{name}_hnsw"), db, queries, "HNSW16");
    eprintln!("{name} HNSW16: R@1/5/10 in RAM {file:?}, through Milvus {engine:?}");
    for (e, f) in engine.iter().zip(&file) {
        assert!(
            (e - f).abs() <= 1.0,
            "HNSW16 Recall@1/5/10 through Milvus {engine:?} vs the file {file:?}"
        );
    }
}

#[test]
fn the_synthetic_city_has_the_files_recall_through_milvus() {
    let Some(addr) = milvus() else { return };
    let _turn = shared_turn();
    let f = fixture();
    let queries = load_images(&f.dir.join("city"), Role::Queries, &LoadOptions::default()).unwrap();
    check_recalls(&addr, "vgloc_t_city", &f.db, &queries);
}

/// The heads of today's methods (random, seeded: what is compared is the backend) store
/// their descriptors in Milvus as the file does: SALAD's (16 clusters here, for the tiny
/// model's 6×8 maps), BoQ's 16384 (proj 512 × 32 rows), MixVPR's, Conv-AP's. FLAT's Recall@1/5/10 through Milvus equals the file's.
#[test]
fn todays_heads_have_the_files_recall_through_milvus() {
    let Some(addr) = milvus() else { return };
    let _turn = shared_turn();
    let f = fixture();
    let city = f.dir.join("city");
    let queries = load_images(&city, Role::Queries, &LoadOptions::default()).unwrap();
    for kind in [
        AggregatorKind::Salad,
        AggregatorKind::Boq,
        AggregatorKind::Mixvpr,
        AggregatorKind::Convap,
    ] {
        let records = load_images(&city, Role::Database, &LoadOptions::default()).unwrap();
        let mut opts = gem_options();
        opts.aggregator = AggregatorSpec {
            kind,
            seed: 7,
            // The tiny model's 6×8 maps: SALAD needs more locations than clusters.
            clusters: 16,
            ..Default::default()
        };
        let db = build_database(&f.model, f.card.clone(), records, &opts).unwrap();
        let name = format!("vgloc_t_head_{kind}");
        let (file, engine) = recalls_in_ram_and_in_milvus(&addr, &name, &db, &queries, "Flat");
        eprintln!(
            "{kind} (dim {}): R@1/5/10 in RAM {file:?}, through Milvus {engine:?}",
            db.meta.dim
        );
        assert_eq!(
            engine, file,
            "{kind}: FLAT Recall@1/5/10 through Milvus vs the file"
        );
    }
}

#[test]
fn the_corridor_has_the_files_recall_through_milvus() {
    let Some(addr) = milvus() else { return };
    let _turn = shared_turn();
    let Some(root) = common::shared(
        "data/corridor/derived_gmberton_pseudo_utm/images/test",
        Path::is_dir,
        "is absent (a fresh clone has no ../shared): the corridor's Recall@N through Milvus \
         is not checked",
    ) else {
        return;
    };
    // The fixture's tiny model at 96×128 and GeM: what is compared is the backend, not the model.
    let f = fixture();
    let records = load_images(&root, Role::Database, &LoadOptions::default()).unwrap();
    let queries = load_images(&root, Role::Queries, &LoadOptions::default()).unwrap();
    assert_eq!((records.len(), queries.len()), (111, 111));
    let db = build_database(&f.model, f.card.clone(), records, &gem_options()).unwrap();
    check_recalls(&addr, "vgloc_t_corridor", &db, &queries);
}

#[test]
fn hnsw_in_milvus_finds_nearly_the_exact_neighbours() {
    let Some(addr) = milvus() else { return };
    let _turn = shared_turn();
    let f = fixture();
    let (_, store) = pushed(&addr, "vgloc_t_hnsw", Some("HNSW16"));
    assert_eq!(store.facts().index_type, "HNSW16");
    let (k, mut found, mut total) = (10, 0, 0);
    for q in f.queries.iter().take(10) {
        let d = descriptor(q);
        let got: Vec<u64> = store.search(&d, k, &SearchParams::default(), None).unwrap()[0]
            .iter()
            .map(|h| h.id)
            .collect();
        let want: Vec<u64> = f.db.search(&d, k).unwrap()[0]
            .iter()
            .map(|n| n.index as u64)
            .collect();
        found += got.iter().filter(|i| want.contains(i)).count();
        total += k;
    }
    let recall = found as f64 / total as f64;
    assert!(
        recall >= 0.95,
        "HNSW16 recall of the exact top-{k}: {recall}"
    );
}

#[test]
fn two_replicas_share_one_collection_and_see_each_others_adds() {
    let Some(addr) = milvus() else { return };
    let _turn = shared_turn();
    let f = fixture();
    let (u, _) = pushed(&addr, "vgloc_t_replicas", Some("Flat"));
    let a = admin_server(&u);
    let b = admin_server(&u);
    let file = main_server();
    // Fresh clients (no insert of their own) read what Milvus has applied so far.
    for r in [a, b] {
        let t = Instant::now();
        while images(r) != f.db.len() as u64 {
            assert!(
                t.elapsed() < Duration::from_secs(30),
                "the push never became visible"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }
    for q in f.queries.iter().take(4) {
        let body = read(q);
        let want = ids(&localize_ok(file, "?k=10", "image/jpeg", &body));
        assert_eq!(ids(&localize_ok(a, "?k=10", "image/jpeg", &body)), want);
        assert_eq!(ids(&localize_ok(b, "?k=10", "image/jpeg", &body)), want);
    }
    let info = get(a, "/v1/info").json();
    assert_eq!(info["backend"], "milvus");
    assert_eq!(info["database_images"], f.db.len() as u64);
    // An image added through A: A finds it at once, B within Milvus's staleness bound.
    let jpeg = read(&f.queries[5]);
    let zone = zone();
    let mut parts = position("123456.5", "4567890.25", &zone);
    parts.extend([
        Part::Text("name", "from-replica-a.jpg"),
        Part::File("image", "x.jpg", &jpeg),
    ]);
    // The same zone number in the other hemisphere is another plane: refused, as in RAM.
    let south = zone
        .as_ref()
        .map(|z| format!("{}M", z.trim_end_matches(char::is_alphabetic)));
    let mut wrong = position("123456.5", "4567890.25", &south);
    wrong.push(Part::File("image", "x.jpg", &jpeg));
    let r = add(a, &wrong);
    assert_eq!(
        (r.status, r.code()),
        (409, "zone_mismatch".into()),
        "{}",
        r.text()
    );
    let r = add(a, &parts);
    assert_eq!(r.status, 201, "{}", r.text());
    let id = r.json()["id"].as_u64().unwrap();
    assert!(id >= f.db.len() as u64);
    let top = &localize_ok(a, "?k=1", "image/jpeg", &jpeg)["candidates"][0];
    assert_eq!(top["id"], id, "replica A: {top}");
    assert_eq!(top["path"], "uploaded/from-replica-a.jpg");
    let t = Instant::now();
    loop {
        let top = localize_ok(b, "?k=1", "image/jpeg", &jpeg)["candidates"][0].clone();
        if top["id"] == id {
            assert_eq!(top["utm_north"], 4567890.25);
            eprintln!("replica B found the image after {:?}", t.elapsed());
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "replica B never found it"
        );
        std::thread::sleep(Duration::from_millis(250));
    }
    // Snapshots are for files.
    let snap = post_with(a, "/v1/snapshot", &[("Authorization", &bearer())], b"");
    assert_eq!(snap.status, 409, "{}", snap.text());
}

/// A database of `dim`-dimensional random rows under `pipeline`, zone 33T.
fn other_database(dim: usize, pipeline: PipelineBlob) -> Database {
    let records: Vec<ImageRecord> = (0..40)
        .map(|i| {
            let name = format!("@{}@5000000@33@T@@@{i}@.jpg", 400_000 + 10 * i);
            ImageRecord {
                path: name.clone().into(),
                tag: GeoTag::parse_file_name(&name).unwrap(),
            }
        })
        .collect();
    let mut rng = vgloc::rng::Rng::new(3);
    let data: Vec<f32> = (0..40 * dim).map(|_| rng.normal()).collect();
    let meta = DbMeta {
        vgloc_version: "test".into(),
        pipeline,
        metric: vgloc::index::Metric::InnerProduct,
        dim,
        records,
    };
    Database::build(meta, data, &IndexOptions::default()).unwrap()
}

fn load_error(db: &Path) -> String {
    match Service::load(db, None, &vgloc::model::runtime::RuntimeOptions::default()) {
        Ok(_) => panic!("{} loaded", db.display()),
        Err(e) => format!("{e:#}"),
    }
}

#[test]
fn bad_collections_fail_at_start_up_with_the_reason() {
    let Some(addr) = milvus() else { return };
    let _turn = shared_turn();
    let f = fixture();
    // Nothing listens on port 9 of this host.
    let e = load_error(Path::new("milvus://127.0.0.1:9/city"));
    assert!(e.contains("does not answer"), "{e}");
    let e = load_error(&url(&addr, "vgloc_t_missing"));
    assert!(e.contains("no collection"), "{e}");
    // `vgloc serve` itself exits with the reason (no panic).
    let missing = url(&addr, "vgloc_t_missing");
    for (db, reason) in [
        ("milvus://127.0.0.1:9/city", "does not answer"),
        (missing.to_str().unwrap(), "no collection"),
    ] {
        let (ok, _, err) = common::vg(&["serve", "--bind", "127.0.0.1:0", "--db", db]);
        assert!(!ok, "vgloc serve --db {db} started");
        assert!(err.contains(reason) && !err.contains("panicked"), "{err}");
    }
    // Another dimension, same pipeline: the model's descriptors do not fit.
    let wide = other_database(f.db.meta.dim + 8, f.db.meta.pipeline.clone());
    let u = url(&addr, "vgloc_t_wide");
    push_to(&wide, &u, None, true).unwrap();
    let e = load_error(&u);
    assert!(e.contains("dimension"), "{e}");
    // Another pipeline: a model of another hash.
    let mut p: serde_json::Value = serde_json::from_str(f.db.meta.pipeline.json()).unwrap();
    p["model"]["sha256"] = "00".repeat(32).into();
    let other = other_database(
        f.db.meta.dim,
        PipelineBlob::from_json(p.to_string()).unwrap(),
    );
    let u = url(&addr, "vgloc_t_foreign");
    push_to(&other, &u, None, true).unwrap();
    let e = load_error(&u);
    assert!(e.contains("sha256"), "{e}");
    // Pushing over an existing collection needs --replace.
    let e = push_to(&other, &u, None, false).err().unwrap().to_string();
    assert!(e.contains("--replace"), "{e}");
    // Specs without a Milvus index are refused before anything is written.
    let e = push_to(
        &f.db,
        &url(&addr, "vgloc_t_pq"),
        Some("PQ8".parse().unwrap()),
        true,
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("no Milvus counterpart"), "{e}");
    assert!(open_store(&url(&addr, "vgloc_t_pq")).is_err());
}

/// Nothing impossible goes into a collection: an add through the store (whatever its caller
/// checked) and a push of an old file with a bad row are refused with the rule, and the
/// collection keeps what it had.
#[test]
fn impossible_geotags_never_enter_a_collection() {
    let Some(addr) = milvus() else { return };
    let _turn = shared_turn();
    let f = fixture();
    let (_, mut store) = pushed(&addr, "vgloc_t_rules", Some("Flat"));
    let n = store.count().unwrap();
    let d = descriptor(&f.queries[0]);
    let mut bad = f.db.meta.records[0].clone();
    bad.path = "uploaded/bad.jpg".into();
    bad.tag.east = 50.0;
    let e = format!("{:#}", store.add(vec![bad.clone()], &d).unwrap_err());
    assert!(
        e.contains("utm_east = 50: a UTM easting lies in 100000..=900000"),
        "{e}"
    );
    assert_eq!(store.count().unwrap(), n);
    let mut old = f.db.clone();
    old.meta.records[2].tag = GeoTag {
        lat: Some(0.0),
        lon: Some(0.0),
        ..old.meta.records[2].tag.clone()
    };
    let e = match push_to(&old, &url(&addr, "vgloc_t_rules_old"), None, true) {
        Ok(_) => panic!("a database with an impossible row was pushed"),
        Err(e) => format!("{e:#}"),
    };
    assert!(
        e.contains("row 2: lat = 0") && e.contains("vgloc check"),
        "{e}"
    );
}
