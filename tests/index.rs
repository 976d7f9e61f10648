//! The descriptor database through its public API: every index type's recall of the exact
//! top-10 on random and clustered data, sharding, persistence, corruption, online adds.
//!
//! Data: 4000 database and 100 query vectors of dimension 32 (unit norm), either i.i.d.
//! Gaussian ("random", the hard case) or 40 Gaussian clusters ("clustered", like place
//! descriptors). Floors are the recall measured when the test was written minus a margin.

use vgloc::dataset::{GeoTag, ImageRecord};
use vgloc::index::{Database, DbMeta, Index, IndexOptions, IndexSpec, Metric, SearchParams};
use vgloc::rng::Rng;

const DIM: usize = 32;
const N: usize = 4000;
const NQ: usize = 100;
const K: usize = 10;

fn normalize(v: &mut [f32]) {
    for r in v.chunks_exact_mut(DIM) {
        let n = r.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
        r.iter_mut().for_each(|x| *x /= n);
    }
}

fn random(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    let mut v: Vec<f32> = (0..n * DIM).map(|_| rng.normal()).collect();
    normalize(&mut v);
    v
}

fn clustered(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(1000);
    let centers: Vec<f32> = (0..40 * DIM).map(|_| rng.normal()).collect();
    let mut rng = Rng::new(seed);
    let mut v = Vec::with_capacity(n * DIM);
    for _ in 0..n {
        let c = rng.below(40);
        v.extend((0..DIM).map(|j| centers[c * DIM + j] + 0.35 * rng.normal()));
    }
    normalize(&mut v);
    v
}

fn exact(db: &[f32], q: &[f32], metric: Metric) -> Vec<Vec<usize>> {
    vgloc::index::search(db, DIM, q, K, metric)
        .unwrap()
        .into_iter()
        .map(|l| l.into_iter().map(|n| n.index).collect())
        .collect()
}

fn recall(got: &[Vec<vgloc::index::Neighbor>], want: &[Vec<usize>]) -> f64 {
    let hits: usize = got
        .iter()
        .zip(want)
        .map(|(g, w)| g.iter().filter(|n| w.contains(&n.index)).count())
        .sum();
    hits as f64 / (want.len() * K) as f64
}

fn opts(spec: &str, shards: usize) -> IndexOptions {
    IndexOptions {
        spec: spec.parse().unwrap(),
        shards,
        seed: 3,
    }
}

const PARAMS: SearchParams = SearchParams {
    nprobe: 8,
    ef_search: 64,
};

/// (spec, floor on random data, floor on clustered data); nprobe 8 (IMI: 64), efSearch 64.
const FLOORS: &[(&str, f64, f64)] = &[
    ("Flat", 1.0, 1.0),
    ("IVF64,Flat", 0.50, 0.95),
    ("PQ16", 0.75, 0.45),
    ("IVF64,PQ16", 0.50, 0.70),
    ("IMI2x4,PQ16", 0.65, 0.55),
    ("HNSW16", 0.93, 0.95),
];

#[test]
fn every_index_type_reaches_its_recall_floor() {
    for (name, data, queries) in [
        ("random", random(N, 1), random(NQ, 2)),
        ("clustered", clustered(N, 1), clustered(NQ, 2)),
    ] {
        for metric in [Metric::InnerProduct, Metric::L2] {
            let want = exact(&data, &queries, metric);
            for &(spec, floor_random, floor_clustered) in FLOORS {
                let floor = if name == "random" {
                    floor_random
                } else {
                    floor_clustered
                };
                let ix = Index::build(DIM, metric, data.clone(), &opts(spec, 1)).unwrap();
                assert_eq!(ix.len(), N);
                // IMI cells are 16× smaller than IVF64's: visit more of them.
                let params = if spec.starts_with("IMI") {
                    SearchParams {
                        nprobe: 64,
                        ..PARAMS
                    }
                } else {
                    PARAMS
                };
                let got = ix.search(&queries, K, &params).unwrap();
                let r = recall(&got, &want);
                eprintln!(
                    "{name} {metric:?} {spec}: recall {r:.3} (floor {floor}), {} bytes",
                    ix.memory_bytes()
                );
                assert!(
                    r >= floor,
                    "{name} {metric:?} {spec}: recall {r:.3} < {floor}"
                );
                // Scores are ordered best first.
                for l in &got {
                    let ok = l.windows(2).all(|w| match metric {
                        Metric::InnerProduct => w[0].score >= w[1].score,
                        Metric::L2 => w[0].score <= w[1].score,
                    });
                    assert!(ok, "{spec}: results not sorted");
                }
            }
        }
    }
}

#[test]
fn sharded_equals_unsharded_for_exact_and_inverted_lists() {
    let data = clustered(2501, 7);
    let queries = clustered(37, 8);
    for metric in [Metric::InnerProduct, Metric::L2] {
        for spec in ["Flat", "IVF32,Flat", "IVF32,PQ8"] {
            let one = Index::build(DIM, metric, data.clone(), &opts(spec, 1)).unwrap();
            let a = one.search(&queries, K, &PARAMS).unwrap();
            for shards in [2, 3, 8] {
                let many = Index::build(DIM, metric, data.clone(), &opts(spec, shards)).unwrap();
                assert_eq!(many.num_shards(), shards);
                assert_eq!(
                    many.search(&queries, K, &PARAMS).unwrap(),
                    a,
                    "{spec} {metric:?} {shards} shards"
                );
            }
        }
    }
    // Flat is exact: the free function agrees too.
    let want = exact(&data, &queries, Metric::L2);
    let ix = Index::build(DIM, Metric::L2, data, &opts("Flat", 4)).unwrap();
    let got = ix.search(&queries, K, &PARAMS).unwrap();
    assert_eq!(
        got.iter()
            .map(|l| l.iter().map(|n| n.index).collect::<Vec<_>>())
            .collect::<Vec<_>>(),
        want
    );
}

fn meta(n: usize, metric: Metric) -> DbMeta {
    let pipeline = serde_json::from_value(serde_json::json!({
        "model": {
            "path": "m.onnx",
            "sha256": "ab",
            "card": {"name": "m", "preprocess": vgloc::model::Preprocess::default()}
        },
        "aggregator": null,
        "pca": null
    }))
    .unwrap();
    DbMeta {
        vgloc_version: "test".into(),
        pipeline,
        metric,
        dim: DIM,
        records: (0..n).map(|i| record(i as f64)).collect(),
    }
}

fn record(east: f64) -> ImageRecord {
    let name = format!("@{east}@{}@33@T@@@.jpg", 5000.0 + east);
    ImageRecord {
        path: name.clone().into(),
        tag: GeoTag::parse_file_name(&name).unwrap(),
    }
}

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("vgloc-index-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn save_load_round_trip_gives_identical_results_and_bad_files_are_refused() {
    let dir = tmp("persist");
    let data = clustered(1500, 11);
    let queries = clustered(20, 12);
    let specs = [
        "Flat",
        "IVF16,Flat",
        "PQ8",
        "IVF16,PQ8",
        "IMI2x3,PQ8",
        "HNSW8",
    ];
    for (i, spec) in specs.iter().enumerate() {
        let metric = if i % 2 == 0 {
            Metric::InnerProduct
        } else {
            Metric::L2
        };
        let db = Database::build(meta(1500, metric), data.clone(), &opts(spec, 1 + i % 3)).unwrap();
        let path = dir.join(format!("{i}.vgdb"));
        db.save(&path).unwrap();
        let back = Database::load(&path).unwrap();
        assert_eq!(back.index_type(), *spec);
        assert_eq!(back.shards(), 1 + i % 3);
        assert_eq!(back.len(), 1500);
        assert_eq!(back.memory_bytes(), db.memory_bytes(), "{spec}");
        assert_eq!(back.descriptors(), db.descriptors(), "{spec}");
        assert_eq!(
            back.descriptors_exact(),
            IndexSpec::stores_raw(&spec.parse().unwrap())
        );
        assert_eq!(
            back.search_with(&queries, K, &PARAMS).unwrap(),
            db.search_with(&queries, K, &PARAMS).unwrap(),
            "{spec}"
        );

        let bytes = std::fs::read(&path).unwrap();
        let refused = |b: &[u8], what: &str| {
            std::fs::write(&path, b).unwrap();
            let e = format!("{:#}", Database::load(&path).unwrap_err());
            assert!(e.contains(what), "{spec}: {e}");
        };
        refused(&bytes[..bytes.len() / 2], "checksum");
        refused(&bytes[..bytes.len() - 1], "checksum");
        refused(&bytes[..30], "truncated");
        for at in [20, bytes.len() / 3, bytes.len() - 40] {
            let mut flipped = bytes.clone();
            flipped[at] ^= 0x10;
            refused(&flipped, "checksum");
        }
        let mut future = bytes.clone();
        future[8..12].copy_from_slice(&7u32.to_le_bytes());
        refused(&future, "format version 7 is not supported");
        let mut other = bytes.clone();
        other[..8].copy_from_slice(b"PK\x03\x04abcd");
        refused(&other, "bad magic");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn added_images_are_found_and_saved() {
    let dir = tmp("add");
    let data = clustered(1200, 21);
    let (old, new) = data.split_at(1000 * DIM);
    for spec in [
        "Flat",
        "IVF16,Flat",
        "PQ16",
        "IVF16,PQ16",
        "IMI2x3,PQ16",
        "HNSW8",
    ] {
        for shards in [1, 3] {
            let mut db = Database::build(
                meta(1000, Metric::InnerProduct),
                old.to_vec(),
                &opts(spec, shards),
            )
            .unwrap();
            let records: Vec<ImageRecord> = (1000..1200).map(|i| record(i as f64)).collect();
            db.add(records, new).unwrap();
            assert_eq!(db.len(), 1200);
            assert_eq!(db.meta.records[1100], record(1100.0));
            let hits = db.search_with(new, K, &PARAMS).unwrap();
            // Each new vector finds itself (PQ types: among its top 10).
            let found = hits.iter().enumerate().filter(|(i, h)| {
                let me = 1000 + i;
                if IndexSpec::stores_raw(&spec.parse().unwrap()) {
                    h[0].index == me
                } else {
                    h.iter().any(|n| n.index == me)
                }
            });
            let found = found.count();
            assert!(
                found >= 190,
                "{spec} x{shards}: {found}/200 new images found"
            );
            let path = dir.join("db.vgdb");
            db.save(&path).unwrap();
            let back = Database::load(&path).unwrap();
            assert_eq!(back.len(), 1200);
            assert_eq!(back.search_with(new, K, &PARAMS).unwrap(), hits, "{spec}");
        }
    }
    // Bad input leaves the database unchanged.
    let mut db =
        Database::build(meta(1000, Metric::L2), old.to_vec(), &opts("IVF16,Flat", 2)).unwrap();
    assert!(db.add(vec![record(1.0)], &new[..DIM - 1]).is_err());
    assert!(db.add(vec![record(1.0)], &[f32::NAN; DIM]).is_err());
    assert_eq!(db.len(), 1000);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_specs_and_sizes_are_refused_clearly() {
    let e = "IVF,PQ8".parse::<IndexSpec>().unwrap_err().to_string();
    assert!(
        e.contains("IVF{nlist},PQ{M}") && e.contains("HNSW{M}"),
        "{e}"
    );
    let e = "Annoy".parse::<IndexSpec>().unwrap_err().to_string();
    assert!(e.contains("unknown index spec \"Annoy\""), "{e}");
    let data = random(300, 5);
    let build = |spec: &str| {
        Database::build(meta(300, Metric::L2), data.clone(), &opts(spec, 1))
            .map(|_| ())
            .unwrap_err()
            .to_string()
    };
    assert!(build("PQ5").contains("does not divide"));
    assert!(build("IVF1024,Flat").contains("at least 1024"));
    assert!(build("IMI2x4,PQ1").contains("even"));
    let e = Database::build(meta(100, Metric::L2), random(100, 5), &opts("PQ8", 1))
        .unwrap_err()
        .to_string();
    assert!(e.contains("256 training"), "{e}");
    let e = Database::build(meta(300, Metric::L2), data.clone(), &opts("Flat", 0))
        .unwrap_err()
        .to_string();
    assert!(e.contains("shards"), "{e}");
}
