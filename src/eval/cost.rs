//! The cost side of an evaluation (thesis §1.1, Table 4.4): backbone FLOPs at the sizes
//! actually run, parameters, model size and the database memory, next to Recall@N.

use crate::aggregate::HeadCost;
use crate::index::Database;
use crate::model::info::{model_info, ModelInfo};
use serde::Serialize;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Beyond this many distinct query input sizes (`single_query` on mixed-size queries) the
/// FLOPs of the others are scaled by pixel count from the database size instead of being
/// measured, since each measurement re-analyses the model.
const MAX_MEASURED_SIZES: usize = 8;

/// Model and database costs of an evaluation.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CostReport {
    /// Database (hard-resize) input size `[height, width]`.
    pub input_size: [usize; 2],
    /// Backbone FLOPs for one image at `input_size` (2 per multiply-add in Conv/MatMul/Gemm).
    pub backbone_flops: Option<u64>,
    /// Backbone FLOPs per query with the test method (five crops: five runs).
    pub query_flops_per_image: Option<f64>,
    /// Backbone runs per query (1, or 5 for the crop methods).
    pub backbone_runs_per_query: f64,
    /// Number of backbone parameters.
    pub params: Option<u64>,
    /// Bytes of the parameters.
    pub model_size_bytes: Option<u64>,
    /// `model_size_bytes / 2^20`, as the benchmark's tables.
    pub model_size_mb: Option<f64>,
    /// Table 4.4's estimate of the database memory: N × d × 4 bytes (float32 descriptors).
    pub db_memory_estimate_bytes: usize,
    /// The measured memory's vectors (N × d × 4) or PQ codes (N × M bytes).
    pub db_memory_payload_bytes: usize,
    /// The rest of the measured memory: ids, norms, centroids, codebooks, graphs.
    pub db_memory_overhead_bytes: usize,
    /// The aggregation head's parameters and FLOPs per image, on the map the backbone
    /// gives at `input_size` (when its channels and stride are known).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub head: Option<HeadCost>,
    /// Why the model figures are missing, if they are.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub model_info_error: Option<String>,
}

/// Measures the model at `path` at the database size and at the query sizes in `runs`
/// (backbone runs by `(height, width)` over `num_queries` queries), next to `db`'s memory.
pub fn cost_report(
    path: &Path,
    input: (usize, usize),
    runs: &BTreeMap<(usize, usize), usize>,
    num_queries: usize,
    db: &Database,
) -> CostReport {
    let (num_database, dim) = (db.len(), db.meta.dim);
    let payload = db.index().payload_bytes();
    let mut cache: HashMap<(usize, usize), Result<ModelInfo, String>> = HashMap::new();
    let mut info_at = |size: (usize, usize)| -> Result<ModelInfo, String> {
        cache
            .entry(size)
            .or_insert_with(|| model_info(path, Some(size)).map_err(|e| format!("{e:#}")))
            .clone()
    };
    let base = info_at(input);
    let total_runs: usize = runs.values().sum();
    let query_flops = base.as_ref().ok().map(|b| {
        let base_px = (input.0 * input.1) as f64;
        let total: f64 = runs
            .iter()
            .enumerate()
            .map(|(i, (&size, &n))| {
                let per = match (i < MAX_MEASURED_SIZES).then(|| info_at(size)) {
                    Some(Ok(info)) => info.flops as f64,
                    _ => b.flops as f64 * (size.0 * size.1) as f64 / base_px,
                };
                per * n as f64
            })
            .sum();
        total / num_queries.max(1) as f64
    });
    let ok = base.as_ref().ok();
    CostReport {
        input_size: [input.0, input.1],
        backbone_flops: ok.map(|b| b.flops),
        query_flops_per_image: query_flops,
        backbone_runs_per_query: total_runs as f64 / num_queries.max(1) as f64,
        params: ok.map(|b| b.params),
        model_size_bytes: ok.map(|b| b.size_bytes),
        model_size_mb: ok.map(|b| b.size_mb),
        db_memory_estimate_bytes: num_database * dim * 4,
        db_memory_payload_bytes: payload,
        db_memory_overhead_bytes: db.memory_bytes().saturating_sub(payload),
        head: None,
        model_info_error: base.err(),
    }
}
