//! The Milvus backend against a real Milvus Standalone (`VGLOC_TEST_MILVUS=HOST:PORT`; CI
//! and `deploy/milvus-netns.sh` start one in a private network namespace). Without it every
//! test here prints why it skips and passes.
//!
//! The fixture's database (the synthetic city, tiny model, GeM) is pushed into collections
//! and served by `vgloc serve` replicas on 127.0.0.1: FLAT gives the rankings of the file,
//! HNSW nearly; the geographic prior holds; what one replica adds the other finds; bad
//! collections fail at start-up with the reason.

mod common;

use common::{http::*, server::*};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};
use vgloc::dataset::{GeoTag, ImageRecord};
use vgloc::index::{
    open_store, push_to, Database, DbMeta, DescriptorStore, GeoPrior, IndexOptions, IndexSpec,
    PipelineBlob, SearchParams,
};
use vgloc::query::{open_image, Pipeline};
use vgloc::server::service::Service;

/// `HOST:PORT` of the test Milvus, or `None` (with the reason printed) to skip.
fn milvus() -> Option<String> {
    match std::env::var("VGLOC_TEST_MILVUS") {
        Ok(a) if !a.is_empty() => Some(a),
        _ => {
            eprintln!(
                "SKIP: VGLOC_TEST_MILVUS is not set, so no Milvus is reachable for the Milvus \
                 backend tests (run them with deploy/milvus-netns.sh cargo test --release --test milvus)"
            );
            None
        }
    }
}

/// `milvus://ADDR/NAME` as a path (how `--db` takes it).
fn url(addr: &str, name: &str) -> PathBuf {
    PathBuf::from(format!("milvus://{addr}/{name}"))
}

/// The fixture's database pushed into collection `name` under `spec`.
fn pushed(addr: &str, name: &str, spec: Option<&str>) -> (PathBuf, Box<dyn DescriptorStore>) {
    let u = url(addr, name);
    let spec = spec.map(|s| s.parse::<IndexSpec>().unwrap());
    let store = push_to(&fixture().db, &u, spec, true).unwrap();
    (u, store)
}

fn descriptor(q: &Path) -> Vec<f32> {
    let pipeline = Pipeline::open(fixture().db.meta.pipeline.clone(), None).unwrap();
    pipeline
        .describe_image(&open_image(q, u64::MAX).unwrap())
        .unwrap()
}

/// Same ids in the same order, except where two scores tie within float rounding.
fn same_ranking(got: &[(u64, f32)], want: &[(u64, f32)]) -> bool {
    got.len() == want.len()
        && got
            .iter()
            .zip(want)
            .all(|(g, w)| g.0 == w.0 || (g.1 - w.1).abs() < 1e-5)
}

#[test]
fn flat_in_milvus_ranks_as_the_file_and_the_prior_holds() {
    let Some(addr) = milvus() else { return };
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
    // Recall@N through the collection equals the file's.
    let queries = vgloc::dataset::load_images(
        &f.dir.join("city"),
        vgloc::dataset::Role::Queries,
        &Default::default(),
    )
    .unwrap();
    let opts = vgloc::eval::run::EvalOptions {
        threshold_m: 25.0,
        recall_at: vec![1, 5, 10],
        extract: Default::default(),
    };
    let pipeline = Pipeline::open(f.db.meta.pipeline.clone(), None).unwrap();
    let file = vgloc::eval::run::evaluate(&f.db, &pipeline, &queries, &opts).unwrap();
    let engine = vgloc::eval::store::evaluate_store(
        store.as_ref(),
        &pipeline,
        &queries,
        &opts.recall_at,
        opts.threshold_m,
        &opts.extract,
        &params,
        None,
    )
    .unwrap();
    assert_eq!(engine.recall_at, file.report.recall_at);
    assert_eq!(engine.num_database, f.db.len());
    // Every record comes back, in id order.
    let all = store.all_records().unwrap();
    assert_eq!(all.len(), f.db.len());
    assert!(all
        .iter()
        .enumerate()
        .all(|(i, (id, r))| *id == i as u64 && *r == f.db.meta.records[i]));
}

#[test]
fn hnsw_in_milvus_finds_nearly_the_exact_neighbours() {
    let Some(addr) = milvus() else { return };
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
    let f = fixture();
    // Nothing listens on port 9 of this host.
    let e = load_error(Path::new("milvus://127.0.0.1:9/city"));
    assert!(e.contains("does not answer"), "{e}");
    let e = load_error(&url(&addr, "vgloc_t_missing"));
    assert!(e.contains("no collection"), "{e}");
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

/// A TCP forwarder to Milvus that can be cut (open connections shut, new ones refused at
/// once) and restored: Milvus "going away" without stopping it.
struct Forwarder {
    addr: std::net::SocketAddr,
    up: std::sync::Arc<std::sync::atomic::AtomicBool>,
    open: std::sync::Arc<std::sync::Mutex<Vec<std::net::TcpStream>>>,
}

impl Forwarder {
    fn to(target: &str) -> Forwarder {
        use std::sync::atomic::Ordering;
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let f = Forwarder {
            addr,
            up: Default::default(),
            open: Default::default(),
        };
        f.up.store(true, Ordering::SeqCst);
        let (up, open, target) = (f.up.clone(), f.open.clone(), target.to_string());
        std::thread::spawn(move || {
            for client in listener.incoming().flatten() {
                let server = match std::net::TcpStream::connect(&target) {
                    Ok(s) if up.load(Ordering::SeqCst) => s,
                    _ => continue, // dropped: the client sees the connection close
                };
                let mut list = open.lock().unwrap();
                list.push(client.try_clone().unwrap());
                list.push(server.try_clone().unwrap());
                for (mut from, mut to) in [
                    (client.try_clone().unwrap(), server.try_clone().unwrap()),
                    (server, client),
                ] {
                    std::thread::spawn(move || {
                        let _ = std::io::copy(&mut from, &mut to);
                        let _ = to.shutdown(std::net::Shutdown::Both);
                    });
                }
            }
        });
        f
    }

    fn cut(&self) {
        self.up.store(false, std::sync::atomic::Ordering::SeqCst);
        for s in self.open.lock().unwrap().drain(..) {
            let _ = s.shutdown(std::net::Shutdown::Both);
        }
    }

    fn restore(&self) {
        self.up.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

/// Polls `/readyz` until it answers `status` (bounded).
fn readyz_becomes(addr: std::net::SocketAddr, status: u16) -> Reply {
    let t = Instant::now();
    loop {
        let r = get(addr, "/readyz");
        if r.status == status {
            return r;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "/readyz stayed {} ({})",
            r.status,
            r.text()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

#[test]
fn readyz_is_503_while_milvus_is_away_and_200_when_it_is_back() {
    let Some(addr) = milvus() else { return };
    let f = fixture();
    pushed(&addr, "vgloc_t_away", Some("Flat"));
    let fwd = Forwarder::to(&addr);
    let server = start(test_config_for(&url(&fwd.addr.to_string(), "vgloc_t_away")));
    let body = read(&f.queries[0]);
    let t = Instant::now();
    while images(server) != f.db.len() as u64 {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the push never became visible"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let want = ids(&localize_ok(main_server(), "?k=5", "image/jpeg", &body));
    assert_eq!(ids(&localize_ok(server, "?k=5", "image/jpeg", &body)), want);
    fwd.cut();
    let r = readyz_becomes(server, 503);
    assert_eq!(r.code(), "database_unavailable", "{}", r.text());
    let r = post(server, "/localize?k=5", Some("image/jpeg"), &body);
    assert_eq!(r.status, 503, "{}", r.text());
    assert_eq!(r.code(), "database_unavailable");
    assert_eq!(
        get(server, "/healthz").status,
        200,
        "the process itself stays up"
    );
    fwd.restore();
    readyz_becomes(server, 200);
    assert_eq!(ids(&localize_ok(server, "?k=5", "image/jpeg", &body)), want);
}
