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
    let pipeline = vgloc::index::PipelineBlob::from_json(
        serde_json::json!({
        "model": {
            "path": "m.onnx",
            "sha256": "ab",
            "card": {"name": "m", "preprocess": vgloc::model::Preprocess::default()}
        },
        "aggregator": null,
        "pca": null
        })
        .to_string(),
    )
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
    let name = format!("@{}@{}@33@T@@@.jpg", 500_000.0 + east, 5000.0 + east);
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

fn vgloc(args: &[&str]) -> String {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vgloc"))
        .args(args)
        .output()
        .expect("run vgloc");
    assert!(
        out.status.success(),
        "vgloc {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr)
}

#[test]
fn cli_index_add_eval_export_and_bench() {
    let dir = tmp("cli");
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let (city, models, db) = (dir.join("city"), dir.join("models"), dir.join("db.vgdb"));
    vgloc(&[
        "synth",
        "--out",
        &s(&city),
        "--places",
        "12",
        "--size",
        "96",
        "128",
        "--seed",
        "2",
    ]);
    vgloc(&["models", "build", "tiny", "--out", &s(&models)]);
    let model = s(&models.join("tiny.onnx"));
    let index = |spec: &str, shards: &str| {
        vgloc(&[
            "index",
            "--model",
            &model,
            "--aggregator",
            "gem",
            "--resize",
            "96",
            "128",
            "--database",
            &s(&city),
            "--out",
            &s(&db),
            "--index",
            spec,
            "--shards",
            shards,
        ])
    };
    let e = std::process::Command::new(env!("CARGO_BIN_EXE_vgloc"))
        .args([
            "index",
            "--model",
            &model,
            "--aggregator",
            "gem",
            "--database",
            &s(&city),
            "--out",
            &s(&db),
            "--index",
            "IVF,Flat",
        ])
        .output()
        .unwrap();
    assert!(!e.status.success() && String::from_utf8_lossy(&e.stderr).contains("HNSW{M}"));
    assert!(index("HNSW8", "2").contains("index HNSW8, 2 shard(s)"));
    let n0 = Database::load(&db).unwrap().len();
    // The queries are geotagged images too: add them to the database.
    let queries = city.join("images/test/queries");
    let out = vgloc(&["add", "--db", &s(&db), "--images", &s(&queries)]);
    assert!(out.contains("added 12 images"), "{out}");
    let back = Database::load(&db).unwrap();
    assert_eq!(
        (back.len(), back.index_type(), back.shards()),
        (n0 + 12, "HNSW8".into(), 2)
    );
    // Adding the same folder again skips every image.
    assert!(vgloc(&["add", "--db", &s(&db), "--images", &s(&queries)]).contains("added 0 images"));
    // Each query now finds itself: Recall@1 is 100 %.
    let json = dir.join("eval.json");
    vgloc(&[
        "eval",
        "--db",
        &s(&db),
        "--queries",
        &s(&city),
        "--ef-search",
        "32",
        "--nprobe",
        "2",
        "--json",
        &s(&json),
    ]);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["recall_at"]["1"].as_f64(), Some(100.0), "{v}");
    assert_eq!(
        v["db_memory_bytes"].as_u64(),
        Some(back.memory_bytes() as u64)
    );

    let exp = export_matches_the_database(&dir, &db, &city, &back);
    bench_index_scores_the_export(&dir, &exp);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `vgloc export` of `db` (and the city's queries) into `dir/export`: the descriptors and
/// positions of every row; returns the folder.
fn export_matches_the_database(
    dir: &std::path::Path,
    db: &std::path::Path,
    city: &std::path::Path,
    back: &Database,
) -> std::path::PathBuf {
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let exp = dir.join("export");
    vgloc(&[
        "export",
        "--db",
        &s(db),
        "--queries",
        &s(city),
        "--out",
        &s(&exp),
    ]);
    let arr = vgloc::index::npy::read_f32(&exp.join("database.npy")).unwrap();
    assert_eq!((arr.rows, arr.cols), (back.len(), back.meta.dim));
    assert_eq!(arr.data, back.descriptors());
    let csv = std::fs::read_to_string(exp.join("database.csv")).unwrap();
    assert!(csv.starts_with("index,path,utm_east,utm_north,utm_zone,lat,lon\n"));
    assert_eq!(csv.lines().count(), back.len() + 1);
    assert_eq!(
        vgloc::index::npy::read_f32(&exp.join("queries.npy"))
            .unwrap()
            .rows,
        12
    );
    exp
}

/// `vgloc bench index` on the exported descriptors: exact Flat and IVF at nprobe = nlist,
/// geographic recall from the exported positions, and the memory bandwidth probe.
fn bench_index_scores_the_export(dir: &std::path::Path, exp: &std::path::Path) {
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    let bench = dir.join("bench.json");
    vgloc(&[
        "--threads",
        "2",
        "bench",
        "index",
        "--database",
        &s(&exp.join("database.npy")),
        "--queries",
        &s(&exp.join("queries.npy")),
        "--spec",
        "Flat",
        "--spec",
        "IVF4,Flat",
        "--nprobe",
        "1,4",
        "--min-time",
        "0.01",
        "--membw-mib",
        "8",
        "--json",
        &s(&bench),
    ]);
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&bench).unwrap()).unwrap();
    let rows = v["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 3);
    assert_eq!(rows[0]["recall_at_k"].as_f64(), Some(1.0));
    assert_eq!(
        rows[2]["recall_at_k"].as_f64(),
        Some(1.0),
        "nprobe = nlist is exact"
    );
    // Positions come from the exported CSVs: geographic recall is reported, 100 % at R@1.
    assert_eq!(rows[0]["geo_recall_at_1"].as_f64(), Some(100.0));
    assert!(v["membw"]["read_gbps"].as_f64().unwrap() > 0.0);
}

/// Memory as the issue states it: N × d × 4 bytes for Flat, N × M bytes of codes for PQ plus
/// the codebook (256 × d floats) and its squared norms (256 × M floats); the vectors or codes
/// of every other type are the same payload, with its structures on top.
#[test]
fn memory_is_the_payload_plus_stated_overhead() {
    let data = clustered(N, 3);
    let flat = Index::build(DIM, Metric::InnerProduct, data.clone(), &opts("Flat", 1)).unwrap();
    assert_eq!(flat.payload_bytes(), N * DIM * 4);
    assert_eq!(flat.memory_bytes(), N * DIM * 4);
    for m in [8, 16] {
        let pq = Index::build(
            DIM,
            Metric::InnerProduct,
            data.clone(),
            &opts(&format!("PQ{m}"), 1),
        )
        .unwrap();
        assert_eq!(pq.payload_bytes(), N * m);
        assert_eq!(pq.memory_bytes(), N * m + 256 * DIM * 4 + 256 * m * 4);
    }
    for (spec, payload) in [
        ("IVF16,Flat", N * DIM * 4),
        ("IVF16,PQ8", N * 8),
        ("HNSW16", N * DIM * 4),
    ] {
        let ix = Index::build(DIM, Metric::L2, data.clone(), &opts(spec, 2)).unwrap();
        assert_eq!(ix.payload_bytes(), payload, "{spec}");
        assert!(
            ix.memory_bytes() > payload,
            "{spec}: ids, centroids or graph on top"
        );
    }
}
