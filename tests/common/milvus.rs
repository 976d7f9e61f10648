//! The Milvus tests' helpers (`tests/milvus/`): the test Milvus (`VGLOC_TEST_MILVUS`,
//! started by `deploy/milvus-netns.sh`), collection URLs, pushes, and comparing what a
//! collection answers with what the `.vgdb` file it came from answers.

use super::server::fixture;
use std::path::PathBuf;
use std::sync::{RwLock, RwLockReadGuard, RwLockWriteGuard};
use vgloc::dataset::ImageRecord;
use vgloc::eval::run::{evaluate_with, EvalOptions};
use vgloc::eval::store::evaluate_store;
use vgloc::index::{push_to, Database, DescriptorStore, IndexOptions, IndexSpec, SearchParams};
use vgloc::query::extract::ExtractOptions;
use vgloc::query::Pipeline;

/// `HOST:PORT` of the test Milvus, or `None` (with the reason printed) to skip.
pub fn milvus() -> Option<String> {
    match std::env::var("VGLOC_TEST_MILVUS") {
        Ok(a) if !a.is_empty() => Some(a),
        _ => {
            eprintln!(
                "SKIP: VGLOC_TEST_MILVUS is not set, so no Milvus is reachable for the Milvus \
                 backend tests (run them with deploy/milvus-netns.sh cargo test --release \
                 --test milvus)"
            );
            None
        }
    }
}

/// Turns at the one test Milvus. `milvus_recovery`'s tests stop Milvus or cut the
/// connection to it, which would fail whichever other Milvus test runs at the time: they
/// hold this for writing (alone), the others for reading (beside each other, as when the
/// two files were separate binaries run one after the other).
static TURNS: RwLock<()> = RwLock::new(());

/// A turn beside the other tests that leave Milvus running.
pub fn shared_turn() -> RwLockReadGuard<'static, ()> {
    TURNS.read().unwrap_or_else(|e| e.into_inner())
}

/// A turn alone, for a test that stops Milvus or cuts the connection to it.
pub fn own_turn() -> RwLockWriteGuard<'static, ()> {
    TURNS.write().unwrap_or_else(|e| e.into_inner())
}

/// `milvus://ADDR/NAME` as a path (how `--db` takes it).
pub fn url(addr: &str, name: &str) -> PathBuf {
    PathBuf::from(format!("milvus://{addr}/{name}"))
}

/// The fixture's database pushed into collection `name` under `spec`.
pub fn pushed(addr: &str, name: &str, spec: Option<&str>) -> (PathBuf, Box<dyn DescriptorStore>) {
    let u = url(addr, name);
    let spec = spec.map(|s| s.parse::<IndexSpec>().unwrap());
    let store = push_to(&fixture().db, &u, spec, true).unwrap();
    (u, store)
}

/// Same ids in the same order, except where two scores tie within float rounding.
pub fn same_ranking(got: &[(u64, f32)], want: &[(u64, f32)]) -> bool {
    got.len() == want.len()
        && got
            .iter()
            .zip(want)
            .all(|(g, w)| g.0 == w.0 || (g.1 - w.1).abs() < 1e-5)
}

/// Recall@1/5/10 of `db` (searched in RAM) and of its copy in collection `name` under
/// `spec` (the file re-indexed the same way), on `queries` within 25 m. For Flat the
/// top-10 of every query must be the file's as well.
pub fn recalls_in_ram_and_in_milvus(
    addr: &str,
    name: &str,
    db: &Database,
    queries: &[ImageRecord],
    spec: &str,
) -> (Vec<f64>, Vec<f64>) {
    let spec: IndexSpec = spec.parse().unwrap();
    let file = db.clone().with_index(&IndexOptions::from(spec)).unwrap();
    let store = push_to(&file, &url(addr, name), Some(spec), true).unwrap();
    assert_eq!(store.count().unwrap(), file.len());
    let pipeline = Pipeline::open(file.meta.pipeline.clone(), None).unwrap();
    let params = SearchParams::default();
    let opts = EvalOptions {
        threshold_m: 25.0,
        recall_at: vec![1, 5, 10],
        extract: ExtractOptions::default(),
    };
    if spec == IndexSpec::Flat {
        let paths: Vec<PathBuf> = queries.iter().map(|r| r.path.clone()).collect();
        let described = pipeline.describe_paths(&paths, &opts.extract).unwrap();
        let lists = store.search(&described, 10, &params, None).unwrap();
        let want = file.search(&described, 10).unwrap();
        for (got, want) in lists.iter().zip(&want) {
            let got: Vec<(u64, f32)> = got.iter().map(|h| (h.id, h.score)).collect();
            let want: Vec<(u64, f32)> = want.iter().map(|n| (n.index as u64, n.score)).collect();
            assert!(same_ranking(&got, &want), "{got:?}\n{want:?}");
        }
    }
    let in_ram = evaluate_with(&file, &pipeline, queries, &opts, &params).unwrap();
    let engine = evaluate_store(
        store.as_ref(),
        &pipeline,
        queries,
        &opts.recall_at,
        opts.threshold_m,
        &opts.extract,
        &params,
        None,
    )
    .unwrap();
    assert_eq!(engine.num_database, file.len());
    assert_eq!(engine.num_queries, in_ram.report.num_queries);
    let values = |m: &std::collections::BTreeMap<String, f64>| {
        ["1", "5", "10"].iter().map(|n| m[*n]).collect::<Vec<f64>>()
    };
    (values(&in_ram.report.recall_at), values(&engine.recall_at))
}
