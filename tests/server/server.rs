//! The retrieval service, tested through real HTTP on 127.0.0.1: servers started in-process
//! (`vgloc::server::Server`, one per configuration) and, for SIGTERM, the real binary. The
//! database is built once from a small synthetic city and the tiny random-weights model
//! (`tests/common/server.rs`). Every answer is checked against `openapi.yaml`
//! (`tests/common/spec.rs`). This file: answers, metrics, info and the route list; errors,
//! limits, sequences, test-time methods and the admin endpoints have their own
//! modules in `tests/server/`.

use crate::common;

use common::{http::*, server::*, spec::*};

#[test]
fn a_database_image_comes_back_at_rank_1() {
    let f = fixture();
    let addr = main_server();
    for i in [0, 7, f.db_images.len() - 1] {
        let path = &f.db_images[i];
        let v = localize_ok(addr, "", "image/jpeg", &read(path));
        let top = &v["candidates"][0];
        assert_eq!(top["rank"], 1);
        assert_eq!(top["id"], i);
        assert_eq!(top["path"], public(path));
        assert!(top["score"].as_f64().unwrap() > 0.999, "{top}");
        assert_eq!(v["estimate"]["utm_east"], top["utm_east"]);
        // The metadata comes from the file name: @east@north@zone@band@lat@lon@...
        let tag = &f.db.meta.records[i].tag;
        assert_eq!(top["utm_east"].as_f64().unwrap(), tag.east);
        assert_eq!(top["lat"].as_f64(), tag.lat);
        assert_eq!(top["utm_zone"], tag.zone.unwrap().to_string());
    }
    // The same through a multipart form.
    let (ct, body) = multipart(&[("image", &read(&f.db_images[3]))]);
    let v = localize_ok(addr, "?k=2", &ct, &body);
    assert_eq!(v["candidates"][0]["id"], 3);
    assert_eq!(v["candidates"].as_array().unwrap().len(), 2);
}

#[test]
fn query_images_get_the_library_answer() {
    let f = fixture();
    let addr = main_server();
    let pipeline = vgloc::query::Pipeline::open(f.db.meta.pipeline.clone(), None).unwrap();
    for q in f.queries.iter().take(8) {
        let v = localize_ok(addr, "", "image/jpeg", &read(q));
        let c = v["candidates"].as_array().unwrap();
        assert_eq!(c.len(), 10, "default k");
        let img = vgloc::query::open_image(q, u64::MAX).unwrap();
        let d = pipeline.describe_image(&img).unwrap();
        let expected = &f.db.search(&d, 10).unwrap()[0];
        for (i, (got, want)) in c.iter().zip(expected).enumerate() {
            assert_eq!(got["rank"], i + 1);
            assert_eq!(got["id"], want.index);
            assert!((got["score"].as_f64().unwrap() - want.score as f64).abs() < 1e-5);
            assert!(got["lat"].is_number() && got["lon"].is_number());
        }
        let scores: Vec<f64> = c.iter().map(|x| x["score"].as_f64().unwrap()).collect();
        assert!(scores.windows(2).all(|w| w[0] >= w[1]), "{scores:?}");
        assert_eq!(v["estimate"]["utm_north"], c[0]["utm_north"]);
        let t = &v["timings_ms"];
        let part = |k: &str| t[k].as_f64().unwrap();
        assert!(["decode", "extract", "match"]
            .iter()
            .all(|k| part(k) >= 0.0));
        assert!(part("total") >= part("decode") + part("extract") + part("match"));
    }
    let v = localize_ok(addr, "?k=3", "image/png", &read(&f.queries[0]));
    assert_eq!(v["candidates"].as_array().unwrap().len(), 3);
}

#[test]
fn metrics_have_the_expected_series() {
    let f = fixture();
    let addr = main_server();
    localize_ok(addr, "", "image/jpeg", &read(&f.db_images[4]));
    get(addr, "/no-such-page");
    let r = get(addr, "/metrics");
    assert_eq!(r.status, 200);
    conforms("get", Some("/metrics"), &r);
    let m = r.text();
    let n = f.db.len();
    for s in [
        "vgloc_http_requests_total{method=\"POST\",route=\"/localize\",status=\"200\"}".to_string(),
        "vgloc_http_requests_total{method=\"GET\",route=\"unmatched\",status=\"404\"}".into(),
        "vgloc_stage_duration_seconds_bucket{stage=\"decode\"".into(),
        "vgloc_stage_duration_seconds_count{stage=\"extract\"}".into(),
        "vgloc_stage_duration_seconds_sum{stage=\"match\"}".into(),
        "vgloc_stage_duration_seconds_count{stage=\"total\"}".into(),
        "vgloc_http_requests_in_flight ".into(),
        format!("vgloc_database_images {n}"),
        format!("vgloc_descriptor_dim {}", f.db.meta.dim),
        format!("vgloc_database_memory_bytes {}", f.db.memory_bytes()),
        "vgloc_ready 1".into(),
        "vgloc_model_info{".into(),
    ] {
        assert!(m.contains(&s), "missing {s} in\n{m}");
    }
    let count = metric(addr, "vgloc_stage_duration_seconds_count{stage=\"total\"}").unwrap();
    assert!(count >= 1.0);
    assert!(m.contains("model=\"tiny\""), "{m}");
}

#[test]
fn info_and_probes() {
    let f = fixture();
    let addr = main_server();
    for p in ["/healthz", "/readyz", "/v1/info"] {
        let r = get(addr, p);
        assert_eq!(r.status, 200, "{p}: {}", r.text());
        conforms("get", Some(p), &r);
    }
    let v = get(addr, "/v1/info").json();
    assert_eq!(v["database_images"], f.db.len());
    assert_eq!(v["descriptor_dim"], f.db.meta.dim);
    assert_eq!(v["database_memory_bytes"], f.db.memory_bytes());
    assert_eq!(v["model"], "tiny");
    assert!(v["aggregator"].as_str().unwrap().starts_with("gem"));
    assert!(!v["index_type"].as_str().unwrap().is_empty());
    assert_eq!(v["limits"]["max_body_bytes"], MAX_BODY);
    assert_eq!(get(addr, "/readyz").json()["status"], "ready");
}

#[test]
fn openapi_documents_every_route_and_only_those() {
    let paths = spec()["paths"].as_object().unwrap();
    assert_eq!(spec()["openapi"].as_str().unwrap().get(..3), Some("3.1"));
    for (method, path) in vgloc::server::ROUTES {
        let op = &paths[path][method];
        assert!(op.is_object(), "{method} {path} is not in openapi.yaml");
        assert!(op["responses"].as_object().is_some_and(|r| !r.is_empty()));
    }
    let documented: usize = paths
        .values()
        .map(|p| {
            p.as_object()
                .unwrap()
                .keys()
                .filter(|k| *k != "parameters")
                .count()
        })
        .sum();
    assert_eq!(documented, vgloc::server::ROUTES.len());
    // ROUTES is the router's list: each answers (neither 404 nor 405), its path
    // parameters filled with values that exist.
    let addr = main_server();
    for (method, path) in vgloc::server::ROUTES {
        let url = path.replace("{asset}", "app.js").replace("{id}", "0");
        let r = match method {
            "get" => get(addr, &url),
            _ => post(addr, &url, Some("image/jpeg"), b""),
        };
        assert!(
            ![404, 405].contains(&r.status),
            "{method} {path}: {}",
            r.status
        );
        conforms(method, Some(path), &r);
    }
    for name in ["NotFound", "MethodNotAllowed"] {
        assert!(
            spec()["components"]["responses"][name].is_object(),
            "{name}"
        );
    }
}
