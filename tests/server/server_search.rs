//! Search knobs through the service: `[search]` defaults and per-request `nprobe` /
//! `ef_search` on approximate indexes, checked against the library's answer.

use crate::common;

use common::{http::*, server::*, spec::*};
use vgloc::index::{Database, SearchParams};

/// The ids the library ranks first for `q` in `db` with `params`.
fn library_ids(db: &Database, q: &std::path::Path, k: usize, params: &SearchParams) -> Vec<u64> {
    let pipeline = vgloc::query::Pipeline::open(db.meta.pipeline.clone(), None).unwrap();
    let img = vgloc::query::open_image(q, u64::MAX).unwrap();
    let d = pipeline.describe_image(&img).unwrap();
    db.search_with(&d, k, params).unwrap()[0]
        .iter()
        .map(|n| n.index as u64)
        .collect()
}

#[test]
fn nprobe_comes_from_the_config_and_the_request() {
    let f = fixture();
    let path = db_copy("ivf-search", Some("IVF8,Flat"));
    let db = Database::load(&path).unwrap();
    let mut cfg = test_config_for(&path);
    cfg.search.nprobe = 1;
    cfg.search.max_nprobe = 8;
    let addr = start(cfg);
    let info = get(addr, "/v1/info");
    conforms("get", Some("/v1/info"), &info);
    assert_eq!(info.json()["search"]["nprobe"], 1);
    let k = 20;
    let mut differ = false;
    for q in f.queries.iter().take(6) {
        let body = read(q);
        let one = localize_ok(addr, &format!("?k={k}"), "image/jpeg", &body);
        let p1 = SearchParams {
            nprobe: 1,
            ..Default::default()
        };
        assert_eq!(
            ids(&one),
            library_ids(&db, q, k, &p1),
            "config default nprobe=1"
        );
        // All 8 lists: the exact ranking of the Flat database.
        let all = localize_ok(addr, &format!("?k={k}&nprobe=8"), "image/jpeg", &body);
        let exact: Vec<u64> =
            f.db.search(
                &vgloc::query::Pipeline::open(f.db.meta.pipeline.clone(), None)
                    .unwrap()
                    .describe_image(&vgloc::query::open_image(q, u64::MAX).unwrap())
                    .unwrap(),
                k,
            )
            .unwrap()[0]
                .iter()
                .map(|n| n.index as u64)
                .collect();
        assert_eq!(ids(&all), exact);
        differ |= ids(&one) != ids(&all);
    }
    assert!(
        differ,
        "one list of eight never changed a top-{k}: the knob did nothing"
    );
    for q in ["?nprobe=0", "?nprobe=9", "?nprobe=x", "?ef_search=0"] {
        let r = post(
            addr,
            &format!("/localize{q}"),
            Some("image/jpeg"),
            &read(&f.queries[0]),
        );
        conforms("post", Some("/localize"), &r);
        assert_eq!(
            (r.status, r.code().as_str()),
            (400, "invalid_parameter"),
            "{q}"
        );
    }
}

#[test]
fn ef_search_reaches_an_hnsw_database() {
    let f = fixture();
    let path = db_copy("hnsw-search", Some("HNSW4"));
    let db = Database::load(&path).unwrap();
    let addr = start(test_config_for(&path));
    let mut answers = std::collections::HashSet::new();
    for q in f.queries.iter().take(12) {
        for ef in [1, 200] {
            let query = format!("?k=10&ef_search={ef}");
            let v = localize_ok(addr, &query, "image/jpeg", &read(q));
            let p = SearchParams {
                ef_search: ef,
                ..Default::default()
            };
            assert_eq!(ids(&v), library_ids(&db, q, 10, &p), "ef_search={ef}");
            answers.insert((q.clone(), ids(&v)));
        }
    }
    assert!(
        answers.len() > 12,
        "ef_search never changed an answer: the knob did nothing"
    );
}
