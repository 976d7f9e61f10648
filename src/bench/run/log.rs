//! The rows of `vgloc bench run` and its resume log `results.jsonl` (one JSON object per
//! line: a row, or a combination skipped with its reason).

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// One result row: the configuration, where it ran, and its figures.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    /// Unique configuration key (resume).
    pub key: String,
    /// Dataset name.
    pub dataset: String,
    /// Model name and its file's SHA-256.
    pub model: String,
    /// SHA-256 of the ONNX file.
    pub model_sha256: String,
    /// Database input size.
    pub input_size: [usize; 2],
    /// Aggregator description.
    pub aggregator: String,
    /// PCA dimension (0: none).
    pub pca_dim: usize,
    /// Index spec.
    #[serde(default)]
    pub index_spec: String,
    /// Test-time method.
    pub test_method: String,
    /// Majority-voting weight.
    pub majority_weight: f32,
    /// NetVLAD seed.
    pub seed: u64,
    /// Recall@N in percent.
    pub recall_at: BTreeMap<String, f64>,
    /// Queries and database images.
    pub num_queries: usize,
    /// Database images.
    pub num_database: usize,
    /// Descriptor dimension.
    pub descriptor_dim: usize,
    /// Localisation errors (m).
    pub top1_median_m: Option<f64>,
    /// 90th percentile of the top-1 error.
    pub top1_p90_m: Option<f64>,
    /// Median of the weighted estimate's error.
    pub weighted_median_m: Option<f64>,
    /// Backbone GFLOPs per database image and per query (with the test method).
    pub backbone_gflops: Option<f64>,
    /// Backbone GFLOPs per query.
    pub query_gflops: Option<f64>,
    /// Backbone parameters.
    pub params: Option<u64>,
    /// Model size (2^20 bytes).
    pub model_size_mb: Option<f64>,
    /// Database memory, measured and N×d×4.
    pub db_memory_bytes: usize,
    /// Table 4.4's estimate.
    pub db_memory_estimate_bytes: usize,
    /// Of `db_memory_bytes`: the vectors (N×d×4) or PQ codes (N×M).
    #[serde(default)]
    pub db_memory_payload_bytes: usize,
    /// Timings.
    pub extraction_ms_per_image: f64,
    /// Search (and merge) per query.
    pub matching_ms_per_query: f64,
    /// Describing the database images (and fitting NetVLAD / PCA), seconds.
    #[serde(default)]
    pub describe_db_s: f64,
    /// Training and filling the index from the descriptors, seconds.
    pub index_build_s: f64,
    /// `git describe --always --dirty` of the working tree.
    pub git_commit: String,
    /// Host, CPU and thread count.
    pub machine: String,
}

/// A combination that could not be built, with the reason (kept in the resume log).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Skip {
    /// Configuration key, as in [`Row::key`].
    pub key: String,
    /// The error, in one line.
    pub skipped: String,
}

/// A line of `results.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
pub(super) enum LogEntry {
    /// A finished row.
    Row(Box<Row>),
    /// A combination that could not be built.
    Skip(Skip),
}

/// The rows and skips already in the resume log (none when it does not exist yet).
pub(super) fn read_log(log: &Path) -> Result<(Vec<Row>, Vec<Skip>)> {
    let text = match std::fs::read_to_string(log) {
        Ok(s) => s,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Default::default()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", log.display())),
    };
    let (mut rows, mut skips) = (Vec::new(), Vec::new());
    for (i, line) in text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
    {
        match serde_json::from_str(line).with_context(|| {
            format!(
                "line {} of the resume log {} (delete it to start over)",
                i + 1,
                log.display()
            )
        })? {
            LogEntry::Row(r) => rows.push(*r),
            LogEntry::Skip(s) => skips.push(s),
        }
    }
    Ok((rows, skips))
}
