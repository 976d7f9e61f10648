//! Searching the loaded database for one query's descriptors: the geographic prior, the
//! ranked candidates, merged across crops as `vgloc eval` merges them.

use super::near::{place, Near};
use super::service::{ms, search_error, Service};
use crate::index::{GeoPrior, Hit, Neighbor, SearchParams};
use crate::query::test_time::{merge_results, TestTimeOptions};
use crate::server::http::errors::ApiError;
use serde::Serialize;
use std::collections::HashMap;
use std::time::Instant;

/// One ranked database image.
#[derive(Debug, Clone, Serialize)]
pub struct Candidate {
    /// 1 for the best match.
    pub rank: usize,
    /// Row of the image in the database (stable for a given database file).
    pub id: usize,
    /// Image path as recorded when the database was built, made public
    /// ([`super::public_path::public_path`]: never an absolute server path).
    pub path: String,
    /// UTM easting in metres.
    pub utm_east: f64,
    /// UTM northing in metres.
    pub utm_north: f64,
    /// UTM zone such as `33T`, `null` when the file name had none.
    pub utm_zone: Option<String>,
    /// WGS84 latitude, when the file name has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lat: Option<f64>,
    /// WGS84 longitude, when the file name has one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lon: Option<f64>,
    /// Similarity (inner product: higher is closer; l2: squared distance, lower is closer).
    pub score: f32,
}

impl Service {
    /// The prior of `near` in this database's plane (400 when it cannot be placed).
    pub fn prior(&self, near: Option<&Near>) -> Result<Option<GeoPrior>, ApiError> {
        near.map(|n| place(n, &**self.db())).transpose()
    }

    /// The `k` best database images for the descriptors of one query (one per crop), merged
    /// as `vgloc eval` merges them for `tt`'s method, with the time taken; `params` are the
    /// knobs of approximate indexes, `prior` the geographic prior.
    pub fn candidates_with(
        &self,
        descriptors: &[Vec<f32>],
        k: usize,
        tt: &TestTimeOptions,
        params: &SearchParams,
        prior: Option<&GeoPrior>,
    ) -> Result<(Vec<Candidate>, f64), ApiError> {
        let t = Instant::now();
        let db = self.db();
        let flat: Vec<f32> = descriptors.iter().flatten().copied().collect();
        let hits = db
            .search(&flat, tt.method.search_depth(k), params, prior)
            .map_err(search_error)?;
        let metric = db.facts().metric;
        drop(db);
        let (lists, records) = by_id(hits);
        let merged: Vec<Neighbor> = merge_results(&lists, k, tt, metric);
        let out = merged
            .into_iter()
            .enumerate()
            .filter_map(|(i, n)| {
                let r = records.get(&(n.index as u64))?;
                Some(Candidate {
                    rank: i + 1,
                    id: n.index,
                    path: super::public_path::public_path(&r.path),
                    utm_east: r.tag.east,
                    utm_north: r.tag.north,
                    utm_zone: r.tag.zone.map(|z| z.to_string()),
                    lat: r.tag.lat,
                    lon: r.tag.lon,
                    score: n.score,
                })
            })
            .collect();
        Ok((out, ms(t)))
    }
}

/// Neighbour lists keyed by image id (what the crop merging works on) and the records
/// behind them.
fn by_id(
    hits: Vec<Vec<Hit>>,
) -> (
    Vec<Vec<Neighbor>>,
    HashMap<u64, crate::dataset::ImageRecord>,
) {
    let mut records = HashMap::new();
    let lists = hits
        .into_iter()
        .map(|l| {
            l.into_iter()
                .map(|h| {
                    let n = Neighbor {
                        index: h.id as usize,
                        score: h.score,
                    };
                    records.insert(h.id, h.record);
                    n
                })
                .collect()
        })
        .collect();
    (lists, records)
}
