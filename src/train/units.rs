//! A split's units for training and validation: single images, or sequences of F frames
//! (indices into the split's cached frame maps), and their descriptors and Recall@N.

use anyhow::Result;
use rayon::prelude::*;

use super::cache::MapCache;
use super::engine;
use super::net::Net;
use crate::aggregate::matmul_abt;
use crate::dataset::{positives_within, ImageRecord};

/// A split's images, their cached maps, and its units: single images, or sequences of F
/// frames.
pub struct SplitMaps {
    /// Database images (frames).
    pub db_records: Vec<ImageRecord>,
    /// Database maps, one per record.
    pub database: MapCache,
    /// Query images (frames).
    pub q_records: Vec<ImageRecord>,
    /// Query maps, one per record.
    pub queries: MapCache,
    /// Each database unit's frames (indices into `db_records`, frame order).
    pub db_units: Vec<Vec<usize>>,
    /// Each query unit's frames (indices into `q_records`).
    pub q_units: Vec<Vec<usize>>,
    /// Each query unit's positive database units for validation (sorted).
    pub positives: Vec<Vec<usize>>,
}

impl SplitMaps {
    /// Single images: one unit per record, positives within `dist` metres.
    pub fn images(
        db_records: Vec<ImageRecord>,
        database: MapCache,
        q_records: Vec<ImageRecord>,
        queries: MapCache,
        dist: f64,
    ) -> SplitMaps {
        let positives = positives_within(&db_records, &q_records, dist);
        SplitMaps {
            db_units: (0..db_records.len()).map(|i| vec![i]).collect(),
            q_units: (0..q_records.len()).map(|i| vec![i]).collect(),
            positives,
            db_records,
            database,
            q_records,
            queries,
        }
    }
}

/// Unit descriptors of units `ids` (of `units`, frames of `cache`) under `net`, row after
/// row.
pub fn describe(
    net: Net,
    cache: &MapCache,
    units: &[Vec<usize>],
    ids: &[usize],
) -> Result<Vec<f32>> {
    if net.tail.is_some() {
        let maps: Vec<_> = ids
            .iter()
            .flat_map(|&i| units[i].iter().map(|&f| cache.get(f)))
            .collect();
        return engine::describe_through_tail(net, &maps);
    }
    let rows: Vec<Vec<f32>> = ids
        .par_iter()
        .map(|&i| {
            let maps: Vec<_> = units[i].iter().map(|&f| cache.get(f)).collect();
            net.describe_plain(&maps.iter().collect::<Vec<_>>())
        })
        .collect::<Result<_>>()?;
    Ok(rows.concat())
}

/// Recall@1 and @5 (%) of the split's query units against its database units (the split's
/// positives), exact L2 search on the unit descriptors.
pub fn recalls(net: Net, split: &SplitMaps) -> Result<(f64, f64)> {
    let (nd, nq) = (split.db_units.len(), split.q_units.len());
    let all = |n: usize| (0..n).collect::<Vec<_>>();
    let db = describe(net, &split.database, &split.db_units, &all(nd))?;
    let q = describe(net, &split.queries, &split.q_units, &all(nq))?;
    let dim = db.len() / nd.max(1);
    let sims = matmul_abt(&q, nq, dim, &db, nd);
    let (mut r1, mut r5) = (0usize, 0usize);
    for (row, pos) in sims.chunks_exact(nd).zip(&split.positives) {
        let mut order: Vec<usize> = (0..nd).collect();
        order.sort_by(|&a, &b| row[b].total_cmp(&row[a]).then(a.cmp(&b)));
        let hit = |k: usize| {
            order[..k.min(nd)]
                .iter()
                .any(|i| pos.binary_search(i).is_ok())
        };
        r1 += usize::from(hit(1));
        r5 += usize::from(hit(5));
    }
    let pct = |n: usize| 100.0 * n as f64 / nq.max(1) as f64;
    Ok((pct(r1), pct(r5)))
}
