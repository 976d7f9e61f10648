//! The geographic prior of the in-RAM database: only images inside the circle are ranked,
//! Flat gives exactly the full ranking cut to the circle, and every other index ranks the
//! images inside by the scores it stores for them (nothing inside the circle is missed).
//!
//! Data: 3000 unit vectors of dimension 16 in 30 Gaussian clusters, geotagged on a
//! 60 × 50 grid of 10 m cells (zone 33T); priors of 35 m and 120 m radius around points
//! spread over the grid.

use vgloc::dataset::{GeoTag, ImageRecord};
use vgloc::index::{
    Database, DbMeta, DescriptorStore, GeoPrior, IndexOptions, Metric, PipelineBlob, SearchParams,
};
use vgloc::rng::Rng;

const DIM: usize = 16;
const COLS: usize = 60;
const N: usize = 3000;

fn vectors(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(77);
    let centers: Vec<f32> = (0..30 * DIM).map(|_| rng.normal()).collect();
    let mut rng = Rng::new(seed);
    let mut v = Vec::with_capacity(n * DIM);
    for _ in 0..n {
        let c = rng.below(30);
        v.extend((0..DIM).map(|j| centers[c * DIM + j] + 0.4 * rng.normal()));
    }
    for r in v.chunks_exact_mut(DIM) {
        let norm = r.iter().map(|x| x * x).sum::<f32>().sqrt();
        r.iter_mut().for_each(|x| *x /= norm);
    }
    v
}

fn record(i: usize) -> ImageRecord {
    let (east, north) = (
        400_000.0 + 10.0 * (i % COLS) as f64,
        5_000_000.0 + 10.0 * (i / COLS) as f64,
    );
    let name = format!("@{east}@{north}@33@T@@@{i}@.jpg");
    ImageRecord {
        path: name.clone().into(),
        tag: GeoTag::parse_file_name(&name).unwrap(),
    }
}

fn database(spec: &str) -> Database {
    let meta = DbMeta {
        vgloc_version: "test".into(),
        pipeline: PipelineBlob::from_json("{}".into()).unwrap(),
        metric: Metric::InnerProduct,
        dim: DIM,
        records: (0..N).map(record).collect(),
    };
    let opts = IndexOptions {
        spec: spec.parse().unwrap(),
        ..Default::default()
    };
    Database::build(meta, vectors(N, 1), &opts).unwrap()
}

fn priors() -> Vec<GeoPrior> {
    let mut out = Vec::new();
    for (i, radius_m) in [35.0, 120.0].into_iter().enumerate() {
        for c in 0..6 {
            out.push(GeoPrior {
                east: 400_000.0 + 95.0 * c as f64 + 3.0 * i as f64,
                north: 5_000_000.0 + 80.0 * c as f64 + 7.0,
                radius_m,
            });
        }
    }
    out
}

/// Rows of `db` inside `p`.
fn inside(db: &Database, p: &GeoPrior) -> Vec<usize> {
    (0..db.len())
        .filter(|&i| p.contains(&db.meta.records[i].tag))
        .collect()
}

#[test]
fn flat_prior_is_the_full_ranking_cut_to_the_circle() {
    let db = database("Flat");
    let queries = vectors(12, 9);
    let k = 10;
    for (q, p) in queries.chunks(DIM).zip(priors()) {
        let circle = inside(&db, &p);
        assert!(circle.len() > k, "the test circles hold more than k images");
        let got: Vec<usize> = db.search_near(q, k, &p).unwrap()[0]
            .iter()
            .map(|n| n.index)
            .collect();
        let full: Vec<usize> = db.search(q, N).unwrap()[0]
            .iter()
            .map(|n| n.index)
            .filter(|i| circle.contains(i))
            .take(k)
            .collect();
        assert_eq!(got, full, "prior {p:?}");
        // The unrestricted top-k leaves the circle: the prior changed the answer.
        let plain: Vec<usize> = db.search(q, k).unwrap()[0]
            .iter()
            .map(|n| n.index)
            .collect();
        assert!(plain.iter().any(|i| !circle.contains(i)), "prior {p:?}");
    }
}

#[test]
fn every_index_ranks_the_whole_circle_by_its_own_scores() {
    let queries = vectors(12, 9);
    let k = 8;
    for spec in ["IVF16,Flat", "HNSW8", "PQ4", "IVF16,PQ4", "IMI2x2,PQ4"] {
        let db = database(spec);
        let stored = db.descriptors();
        for (q, p) in queries.chunks(DIM).zip(priors()) {
            let circle = inside(&db, &p);
            let got = &db.search_near(q, k, &p).unwrap()[0];
            assert_eq!(got.len(), k.min(circle.len()), "{spec}");
            // Brute force over what the index stores for the images inside.
            let mut want: Vec<(f32, usize)> = circle
                .iter()
                .map(|&i| {
                    let v = &stored[i * DIM..(i + 1) * DIM];
                    (q.iter().zip(v).map(|(a, b)| a * b).sum(), i)
                })
                .collect();
            want.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
            for (n, w) in got.iter().zip(&want) {
                assert!(circle.contains(&n.index), "{spec}: {} is outside", n.index);
                assert!(
                    (n.score - w.0).abs() < 1e-4,
                    "{spec}: score {} vs {}",
                    n.score,
                    w.0
                );
            }
        }
    }
}

#[test]
fn the_store_interface_applies_the_prior_and_an_empty_circle_gives_nothing() {
    let db = database("HNSW8");
    let q = &vectors(1, 4)[..];
    let p = priors()[3];
    let params = SearchParams::default();
    let hits = DescriptorStore::search(&db, q, 5, &params, Some(&p)).unwrap();
    assert_eq!(hits[0].len(), 5);
    for h in &hits[0] {
        assert!(p.contains(&h.record.tag));
        assert_eq!(h.record, db.meta.records[h.id as usize]);
    }
    let nowhere = GeoPrior {
        east: 0.0,
        north: 0.0,
        radius_m: 10.0,
    };
    assert!(db.search_near(q, 5, &nowhere).unwrap()[0].is_empty());
    assert!(
        db.search_near(&q[..3], 5, &p).is_err(),
        "a query of the wrong size"
    );
}
