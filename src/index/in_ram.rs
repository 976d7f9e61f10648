//! The in-RAM database ([`Database`], a `.vgdb` file) behind [`DescriptorStore`], and its
//! geographic prior.
//!
//! The prior ranks every image inside the circle by brute force over the vectors the index
//! keeps for them ([`super::Index::reconstruct_rows`]): exact vectors for Flat, IVF-Flat
//! and HNSW, PQ reconstructions for PQ, IVF-PQ and IMI (whose inner product or L2 distance
//! with the query is the asymmetric distance those indexes rank by). No inverted list or
//! graph is walked, so `nprobe` / `ef_search` do not apply and nothing inside the circle is
//! missed: for Flat the answer is exactly the full ranking cut to the circle; for the
//! approximate indexes it is their scores without their misses. The cost is one pass over
//! the geotags plus `images in the circle × dim` multiply-adds per query.

use super::backend::{DescriptorStore, GeoPrior, Hit, StoreFacts};
use super::{exact, Database, Neighbor, SearchParams};
use crate::dataset::{check_same_zone, ImageRecord, UtmZone};
use anyhow::{ensure, Result};

impl Database {
    /// The `k` nearest images of each query among those inside `prior` (see the module
    /// documentation for how each index type behaves).
    pub fn search_near(
        &self,
        queries: &[f32],
        k: usize,
        prior: &GeoPrior,
    ) -> Result<Vec<Vec<Neighbor>>> {
        let dim = self.meta.dim;
        ensure!(
            queries.len().is_multiple_of(dim),
            "query descriptors of {} values do not fit dimension {dim}",
            queries.len()
        );
        let rows: Vec<usize> = self
            .meta
            .records
            .iter()
            .enumerate()
            .filter(|(_, r)| prior.contains(&r.tag))
            .map(|(i, _)| i)
            .collect();
        let vectors = self.index().reconstruct_rows(&rows);
        let lists = exact::search(&vectors, dim, queries, k, self.index().metric())?;
        Ok(lists
            .into_iter()
            .map(|l| {
                l.into_iter()
                    .map(|n| Neighbor {
                        index: rows[n.index],
                        score: n.score,
                    })
                    .collect()
            })
            .collect())
    }

    /// Searches with the prior when there is one, with the index otherwise.
    pub fn search_maybe_near(
        &self,
        queries: &[f32],
        k: usize,
        params: &SearchParams,
        prior: Option<&GeoPrior>,
    ) -> Result<Vec<Vec<Neighbor>>> {
        match prior {
            Some(p) => self.search_near(queries, k, p),
            None => self.search_with(queries, k, params),
        }
    }
}

impl DescriptorStore for Database {
    fn facts(&self) -> StoreFacts {
        StoreFacts {
            dim: self.meta.dim,
            metric: self.meta.metric,
            pipeline: self.meta.pipeline.clone(),
            index_type: self.index_type(),
        }
    }

    fn count(&self) -> Result<usize> {
        Ok(self.len())
    }

    fn memory_bytes(&self) -> usize {
        Database::memory_bytes(self)
    }

    fn search(
        &self,
        queries: &[f32],
        k: usize,
        params: &SearchParams,
        prior: Option<&GeoPrior>,
    ) -> Result<Vec<Vec<Hit>>> {
        let lists = self.search_maybe_near(queries, k, params, prior)?;
        Ok(lists
            .into_iter()
            .map(|l| {
                l.into_iter()
                    .filter_map(|n| {
                        Some(Hit {
                            id: n.index as u64,
                            score: n.score,
                            record: self.meta.records.get(n.index)?.clone(),
                        })
                    })
                    .collect()
            })
            .collect())
    }

    fn add(&mut self, records: Vec<ImageRecord>, descriptors: &[f32]) -> Result<Vec<u64>> {
        let first = self.len() as u64;
        let n = records.len() as u64;
        Database::add(self, records, descriptors)?;
        Ok((first..first + n).collect())
    }

    fn zone(&self) -> Option<UtmZone> {
        self.meta.records.iter().find_map(|r| r.tag.zone)
    }

    fn check_zone(&self, record: &ImageRecord) -> Result<()> {
        check_same_zone(self.meta.records.iter().chain(std::iter::once(record))).map(|_| ())
    }

    fn all_records(&self) -> Result<Vec<(u64, ImageRecord)>> {
        Ok(self
            .meta
            .records
            .iter()
            .enumerate()
            .map(|(i, r)| (i as u64, r.clone()))
            .collect())
    }

    fn as_in_ram(&self) -> Option<&Database> {
        Some(self)
    }
}
