//! Recall@N of a database behind [`DescriptorStore`] (a Milvus collection): queries are
//! described with `hard_resize` and searched in the store; positives come from every
//! record the store holds. The same numbers as [`super::run::evaluate_near`] gives for the
//! file the collection was pushed from, when the index ranks the same.

use super::{recall_at, EvalReport};
use crate::dataset::{check_same_zone, positives_within, ImageRecord};
use crate::index::{DescriptorStore, GeoPrior, SearchParams};
use crate::query::extract::ExtractOptions;
use crate::query::Pipeline;
use anyhow::{Context, Result};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

/// Queries per search request.
const SEARCH_BATCH: usize = 64;

/// Describes `queries`, searches `store` (with a prior of `near_radius_m` around each
/// query's geotag, when given) and scores Recall@N at `recall` within `threshold_m`.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_store(
    store: &dyn DescriptorStore,
    pipeline: &Pipeline,
    queries: &[ImageRecord],
    recall: &[usize],
    threshold_m: f64,
    extract: &ExtractOptions,
    params: &SearchParams,
    near_radius_m: Option<f64>,
) -> Result<EvalReport> {
    let all = store
        .all_records()
        .context("reading the database records")?;
    let position: HashMap<u64, usize> = all
        .iter()
        .enumerate()
        .map(|(i, (id, _))| (*id, i))
        .collect();
    let records: Vec<ImageRecord> = all.into_iter().map(|(_, r)| r).collect();
    check_same_zone(records.iter().chain(queries))?;
    let k = recall.iter().copied().max().unwrap_or(1);
    let dim = store.facts().dim;
    let paths: Vec<PathBuf> = queries.iter().map(|r| r.path.clone()).collect();
    crate::query::extract::warm_up(pipeline.backbone().as_ref(), paths.len(), extract)?;
    let t0 = Instant::now();
    let described = pipeline.describe_paths(&paths, extract)?;
    let extraction = t0.elapsed();
    let t1 = Instant::now();
    let mut predictions: Vec<Vec<usize>> = Vec::with_capacity(queries.len());
    for (i, chunk) in described.chunks(SEARCH_BATCH * dim).enumerate() {
        let lists = match near_radius_m {
            None => store.search(chunk, k, params, None)?,
            Some(radius_m) => {
                // One request per query: each has its own circle.
                let mut lists = Vec::new();
                for (j, q) in chunk.chunks(dim).enumerate() {
                    let tag = &queries[i * SEARCH_BATCH + j].tag;
                    let prior = GeoPrior {
                        east: tag.east,
                        north: tag.north,
                        radius_m,
                    };
                    lists.extend(store.search(q, k, params, Some(&prior))?);
                }
                lists
            }
        };
        for l in lists {
            predictions.push(
                l.iter()
                    .map(|h| {
                        position
                            .get(&h.id)
                            .copied()
                            .context("a hit outside the records")
                    })
                    .collect::<Result<_>>()?,
            );
        }
    }
    let matching = t1.elapsed();
    let positives = positives_within(&records, queries, threshold_m);
    let recalls = recall_at(&predictions, &positives, recall);
    let nq = queries.len().max(1) as f64;
    let config = &pipeline.config;
    Ok(EvalReport {
        recall_at: recall
            .iter()
            .zip(&recalls)
            .map(|(n, r)| (n.to_string(), *r))
            .collect(),
        num_queries: queries.len(),
        num_database: records.len(),
        queries_without_positives: positives.iter().filter(|p| p.is_empty()).count(),
        threshold_m,
        descriptor_dim: dim,
        extraction_ms_per_image: extraction.as_secs_f64() * 1e3 / nq,
        matching_ms_per_query: matching.as_secs_f64() * 1e3 / nq,
        db_memory_bytes: store.memory_bytes(),
        model: config.model.card.name.clone(),
        aggregator: config
            .aggregator
            .as_ref()
            .map_or("none (model descriptor)".into(), |a| a.label())
            + &config
                .pca
                .as_ref()
                .map_or(String::new(), |p| format!(" + pca({})", p.out_dim)),
    })
}
