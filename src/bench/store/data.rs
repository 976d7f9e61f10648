//! The descriptors `vgloc bench store` measures: `.npy` files (with the positions of a
//! sibling `.csv` from `vgloc export`), or a clustered set generated in memory.

use crate::dataset::{GeoTag, ImageRecord};
use crate::index::npy;
use crate::rng::Rng;
use anyhow::{ensure, Result};
use std::path::{Path, PathBuf};

/// Metres between the places of a clustered set: far beyond any positive radius, so that a
/// query's positives are exactly the database vectors of its own cluster.
const PLACE_SPACING_M: f64 = 1000.0;

/// Database and query descriptors with their records.
pub struct BenchData {
    /// How the data was made, for the report.
    pub name: String,
    /// Descriptor dimension.
    pub dim: usize,
    /// Database descriptors, `records.len() × dim`.
    pub database: Vec<f32>,
    /// One record per database row (positions when known).
    pub records: Vec<ImageRecord>,
    /// Query descriptors, `query_tags.len() × dim`.
    pub queries: Vec<f32>,
    /// Query positions (`None`: no positions, no geographic recall).
    pub query_tags: Option<Vec<GeoTag>>,
}

fn tag(east: f64, north: f64) -> GeoTag {
    GeoTag {
        east,
        north,
        zone: None,
        lat: None,
        lon: None,
        extra: Vec::new(),
    }
}

/// Reads `database` and `queries` (`.npy`, float32); `X.csv` beside both gives positions.
pub fn from_files(
    database: &Path,
    queries: &Path,
    max_queries: Option<usize>,
) -> Result<BenchData> {
    let db = npy::read_f32(database)?;
    let mut q = npy::read_f32(queries)?;
    ensure!(
        db.cols == q.cols,
        "database dimension {} ≠ query dimension {}",
        db.cols,
        q.cols
    );
    if let Some(m) = max_queries {
        q.rows = q.rows.min(m);
        q.data.truncate(q.rows * q.cols);
    }
    let (dc, qc) = (
        database.with_extension("csv"),
        queries.with_extension("csv"),
    );
    let positions = if dc.is_file() && qc.is_file() {
        let (dp, qp) = (
            crate::bench::positions::read_positions(&dc)?,
            crate::bench::positions::read_positions(&qc)?,
        );
        ensure!(
            dp.len() == db.rows && qp.len() >= q.rows,
            "{} or {} has another number of rows than its .npy",
            dc.display(),
            qc.display()
        );
        Some((dp, qp))
    } else {
        None
    };
    let records = (0..db.rows)
        .map(|i| {
            let (e, n) = positions.as_ref().map_or((0.0, 0.0), |p| p.0[i]);
            ImageRecord {
                path: PathBuf::from(format!("row{i}")),
                tag: tag(e, n),
            }
        })
        .collect();
    let query_tags = positions.map(|p| p.1[..q.rows].iter().map(|&(e, n)| tag(e, n)).collect());
    Ok(BenchData {
        name: format!("{} ({} × {})", database.display(), db.rows, db.cols),
        dim: db.cols,
        database: db.data,
        records,
        queries: q.data,
        query_tags,
    })
}

/// What [`clustered`] draws.
#[derive(Debug, Clone, Copy)]
pub struct ClusterShape {
    /// Database vectors.
    pub n: usize,
    /// Query vectors.
    pub nq: usize,
    /// Dimension.
    pub dim: usize,
    /// Clusters (places).
    pub clusters: usize,
    /// Noise per coordinate, relative to the centres' (standard normal) scale.
    pub noise: f32,
    /// Seed.
    pub seed: u64,
}

/// Clustered unit vectors, as `bench/synthetic.py` draws them: places are Gaussian clusters
/// of Zipf-like sizes (weight 1/√rank); a vector is its centre plus isotropic noise,
/// L2-normalised. Each cluster is a place of its own, so a query's geographic positives
/// are its cluster's database vectors.
pub fn clustered(s: ClusterShape) -> Result<BenchData> {
    ensure!(
        s.n > 0 && s.nq > 0 && s.dim > 0 && s.clusters > 0,
        "a clustered set needs positive sizes"
    );
    let mut rng = Rng::new(s.seed);
    let centres: Vec<f32> = (0..s.clusters * s.dim).map(|_| rng.normal()).collect();
    let mut cumulative = Vec::with_capacity(s.clusters);
    let mut total = 0.0f64;
    for rank in 1..=s.clusters {
        total += 1.0 / (rank as f64).sqrt();
        cumulative.push(total);
    }
    let draw = |count: usize, rng: &mut Rng| -> (Vec<f32>, Vec<usize>) {
        let mut data = Vec::with_capacity(count * s.dim);
        let mut which = Vec::with_capacity(count);
        for _ in 0..count {
            let u = rng.f32() as f64 * total;
            let c = cumulative.partition_point(|&w| w <= u).min(s.clusters - 1);
            let start = data.len();
            for &x in &centres[c * s.dim..(c + 1) * s.dim] {
                data.push(x + s.noise * rng.normal());
            }
            let v = &mut data[start..];
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            v.iter_mut().for_each(|x| *x /= norm);
            which.push(c);
        }
        (data, which)
    };
    let (database, db_clusters) = draw(s.n, &mut rng);
    let (queries, q_clusters) = draw(s.nq, &mut rng);
    let place = |c: usize| tag(c as f64 * PLACE_SPACING_M, 0.0);
    let records = db_clusters
        .iter()
        .enumerate()
        .map(|(i, &c)| ImageRecord {
            path: PathBuf::from(format!("place{c}/row{i}")),
            tag: place(c),
        })
        .collect();
    Ok(BenchData {
        name: format!(
            "clustered {} × {} ({} clusters, noise {}, seed {})",
            s.n, s.dim, s.clusters, s.noise, s.seed
        ),
        dim: s.dim,
        database,
        records,
        queries,
        query_tags: Some(q_clusters.into_iter().map(place).collect()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clustered_vectors_are_unit_and_positions_follow_clusters() {
        let shape = ClusterShape {
            n: 300,
            nq: 20,
            dim: 16,
            clusters: 10,
            noise: 0.5,
            seed: 1,
        };
        let d = clustered(shape).unwrap();
        assert_eq!(d.database.len(), 300 * 16);
        assert_eq!(d.queries.len(), 20 * 16);
        for v in d.database.chunks(16) {
            let n: f32 = v.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-4);
        }
        // Zipf-like sizes: the first cluster is the largest.
        let count = |c: f64| d.records.iter().filter(|r| r.tag.east == c).count();
        assert!(count(0.0) > count(9.0 * PLACE_SPACING_M));
        // A query is closer to its own cluster's vectors on average than to others'.
        let q = &d.queries[..16];
        let own = d.query_tags.as_ref().unwrap()[0].east;
        let mean = |same: bool| {
            let (s, n) = d
                .records
                .iter()
                .zip(d.database.chunks(16))
                .filter(|(r, _)| (r.tag.east == own) == same)
                .fold((0.0f32, 0), |(s, n), (_, v)| {
                    (s + v.iter().zip(q).map(|(a, b)| a * b).sum::<f32>(), n + 1)
                });
            s / n as f32
        };
        assert!(mean(true) > mean(false) + 0.2);
    }
}
