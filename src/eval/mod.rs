//! Recall@N: the share of queries with at least one true positive (a database image within
//! the distance threshold) among the first N retrieved, plus per-query predictions.

pub mod cost;
pub mod estimate;
pub mod pictures;
pub mod run;
pub mod store;

use crate::dataset::ImageRecord;
use crate::index::Neighbor;
use anyhow::{bail, Context, Result};
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

/// Default positive radius in metres (the VG benchmarks' convention).
pub const DEFAULT_THRESHOLD_M: f64 = 25.0;
/// Default N values of Recall@N.
pub const DEFAULT_RECALL_AT: [usize; 4] = [1, 5, 10, 20];

/// Parses a comma-separated list of N values (`"1,5,10"`), refusing 0 and junk.
pub fn parse_recall_list(s: &str) -> Result<Vec<usize>> {
    let mut ns = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let n: usize = part
            .parse()
            .with_context(|| format!("recall value {part:?} is not a positive integer"))?;
        if n == 0 {
            bail!("recall values must be ≥ 1 (got 0)");
        }
        ns.push(n);
    }
    if ns.is_empty() {
        bail!("no recall values given (expected e.g. 1,5,10,20)");
    }
    ns.sort_unstable();
    ns.dedup();
    Ok(ns)
}

/// Recall@N in percent for each N in `ns`, given ranked predictions (database indices) and
/// the positives of each query. Queries without any positive count as failures, as in the
/// reference codebases; callers report how many there are.
pub fn recall_at(predictions: &[Vec<usize>], positives: &[Vec<usize>], ns: &[usize]) -> Vec<f64> {
    let hits_first: Vec<Option<usize>> = predictions
        .iter()
        .zip(positives)
        .map(|(pred, pos)| pred.iter().position(|p| pos.binary_search(p).is_ok()))
        .collect();
    let total = predictions.len().max(1) as f64;
    ns.iter()
        .map(|&n| {
            100.0
                * hits_first
                    .iter()
                    .filter(|h| h.is_some_and(|r| r < n))
                    .count() as f64
                / total
        })
        .collect()
}

/// The machine-readable result of an evaluation (`eval --json`).
#[derive(Debug, Clone, Serialize)]
pub struct EvalReport {
    /// Recall@N in percent, keyed by N.
    pub recall_at: BTreeMap<String, f64>,
    /// Number of queries.
    pub num_queries: usize,
    /// Number of database images.
    pub num_database: usize,
    /// Queries with no database image within the threshold.
    pub queries_without_positives: usize,
    /// Positive radius in metres.
    pub threshold_m: f64,
    /// Descriptor dimension.
    pub descriptor_dim: usize,
    /// Wall time of query description divided by the number of queries.
    pub extraction_ms_per_image: f64,
    /// Wall time of the search divided by the number of queries.
    pub matching_ms_per_query: f64,
    /// RAM held by the database descriptors.
    pub db_memory_bytes: usize,
    /// Model name.
    pub model: String,
    /// Aggregator description.
    pub aggregator: String,
}

/// What `vgloc eval` adds to an [`EvalReport`]: the test method, localisation errors and
/// costs. A separate struct (flattened into the same JSON object by [`FullReport`]) so that
/// code building an `EvalReport` literal (the sequence evaluation) is unaffected.
#[derive(Debug, Clone, Serialize)]
pub struct MethodReport {
    /// The backbone runtime that described the queries (`tract` or `onnxruntime`).
    pub runtime: String,
    /// Test-time method of the queries (the database always uses `hard_resize`).
    pub test_method: String,
    /// Distance decrease per vote (`majority_voting` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub majority_weight: Option<f32>,
    /// Radius of the geographic prior around each query's geotag (`--near-radius`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub near_radius_m: Option<f64>,
    /// Localisation error of the top-1 and weighted position estimates.
    pub localization: estimate::LocalizationReport,
    /// Model FLOPs, parameters and size, and the database memory estimate.
    pub cost: cost::CostReport,
    /// How the queries were fed to the model, and which files: what a figure needs to be
    /// compared with another tool's.
    pub protocol: Protocol,
}

/// The evaluation protocol behind a result (besides the threshold and the query and
/// database counts, which the report has at its top level).
#[derive(Debug, Clone, Serialize)]
pub struct Protocol {
    /// The network input, height × width.
    pub input_size: [usize; 2],
    /// How each image reaches it (`resize`, or a resize then rounding to a multiple).
    pub fit: crate::model::fit::Fit,
    /// The same in words.
    pub fit_label: String,
    /// Per-channel mean subtracted after scaling pixels to [0, 1].
    pub mean: [f32; 3],
    /// Per-channel standard deviation divided by.
    pub std: [f32; 3],
    /// SHA-256 of the ONNX model the database was built with.
    pub model_sha256: String,
    /// SHA-256 of the weights file the model was built from, when its sidecar records it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub weights_sha256: Option<String>,
}

impl Protocol {
    /// The protocol of a database built with `model`.
    pub fn of(model: &crate::query::ModelRef) -> Protocol {
        let p = &model.card.preprocess;
        Protocol {
            input_size: [p.height, p.width],
            fit: p.fit,
            fit_label: p.fit.label(p.height, p.width),
            mean: p.mean,
            std: p.std,
            model_sha256: model.sha256.clone(),
            weights_sha256: model.card.weights_sha256.clone(),
        }
    }

    /// One line for terminals.
    pub fn line(&self) -> String {
        let short = |h: &str| h.chars().take(12).collect::<String>();
        let weights = (self.weights_sha256.as_deref())
            .map_or(String::new(), |w| format!(", weights {}", short(w)));
        format!(
            "protocol: {} · mean {:?} · std {:?} · model sha256 {}{weights}\n",
            self.fit_label,
            self.mean,
            self.std,
            short(&self.model_sha256)
        )
    }
}

/// An [`EvalReport`] and its [`MethodReport`] as one flat JSON object (`eval --json`).
#[derive(Debug, Clone, Serialize)]
pub struct FullReport<'a> {
    /// Recall, sizes and timings.
    #[serde(flatten)]
    pub base: &'a EvalReport,
    /// Test method, localisation and costs.
    #[serde(flatten)]
    pub method: &'a MethodReport,
}

impl FullReport<'_> {
    /// Both tables, for terminals.
    pub fn table(&self) -> String {
        self.base.table() + &self.method.table(self.base)
    }
}

impl EvalReport {
    /// A fixed-width table for terminals.
    pub fn table(&self) -> String {
        let mut s = String::new();
        let mut rows: Vec<(usize, f64)> = self
            .recall_at
            .iter()
            .map(|(n, v)| (n.parse().unwrap_or(usize::MAX), *v))
            .collect();
        rows.sort_by_key(|r| r.0);
        let header: Vec<String> = rows.iter().map(|(n, _)| format!("R@{n}")).collect();
        let values: Vec<String> = rows.iter().map(|(_, v)| format!("{v:.1}")).collect();
        s += &format!(
            "model {} · aggregator {} · dim {}\n",
            self.model, self.aggregator, self.descriptor_dim
        );
        s += &format!(
            "{} queries vs {} database images, positives within {} m",
            self.num_queries, self.num_database, self.threshold_m
        );
        if self.queries_without_positives > 0 {
            s += &format!(" ({} queries have none)", self.queries_without_positives);
        }
        s += "\n";
        s += &header.iter().map(|h| format!("{h:>7}")).collect::<String>();
        s += "\n";
        s += &values.iter().map(|v| format!("{v:>7}")).collect::<String>();
        s += &format!(
            "\nextraction {:.1} ms/image · matching {:.3} ms/query · database {:.2} MB\n",
            self.extraction_ms_per_image,
            self.matching_ms_per_query,
            self.db_memory_bytes as f64 / 1e6
        );
        s
    }
}

impl MethodReport {
    /// Test method, localisation error and cost lines, after `base`'s table.
    pub fn table(&self, base: &EvalReport) -> String {
        let m = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1}"));
        let l = &self.localization;
        let c = &self.cost;
        let mut s = format!(
            "runtime {} · test method {}",
            self.runtime, self.test_method
        );
        if let Some(w) = self.majority_weight {
            s += &format!(" (weight {w})");
        }
        s += &format!(
            "\nlocalisation error: top-1 median {} m, p90 {} m · weighted (top {}, {} m) median {} m, p90 {} m\n",
            m(l.top1_median_m),
            m(l.top1_p90_m),
            l.weighted_k,
            l.cluster_radius_m,
            m(l.weighted_median_m),
            m(l.weighted_p90_m)
        );
        s += &self.protocol.line();
        let gf = |f: f64| format!("{:.2} GFLOPs", f / 1e9);
        s += &format!(
            "backbone at {}×{}: {} · {} params · {} MB · per query {} ({} backbone runs)\n",
            c.input_size[0],
            c.input_size[1],
            c.backbone_flops.map_or("-".into(), |f| gf(f as f64)),
            c.params
                .map_or("-".into(), |p| format!("{:.2} M", p as f64 / 1e6)),
            c.model_size_mb.map_or("-".into(), |v| format!("{v:.2}")),
            c.query_flops_per_image.map_or("-".into(), gf),
            c.backbone_runs_per_query
        );
        if let Some(h) = c.head {
            s += &format!(
                "head: {} params · {:.4} GFLOPs per image\n",
                h.params,
                h.flops as f64 / 1e9
            );
        }
        s += &format!(
            "database memory {:.3} MB = {:.3} MB vectors/codes + {:.3} MB index structures (N×d×4 estimate {:.3} MB)\n",
            base.db_memory_bytes as f64 / 1e6,
            c.db_memory_payload_bytes as f64 / 1e6,
            c.db_memory_overhead_bytes as f64 / 1e6,
            c.db_memory_estimate_bytes as f64 / 1e6
        );
        s
    }
}

/// Writes one CSV row per query: its position, the first positive's rank (empty if none
/// retrieved), and the top-k predictions with their distances in metres and scores.
pub fn write_predictions(
    path: &Path,
    queries: &[ImageRecord],
    database: &[ImageRecord],
    results: &[Vec<Neighbor>],
    positives: &[Vec<usize>],
) -> Result<()> {
    let mut out = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    );
    writeln!(out, "query,query_east,query_north,num_positives,first_positive_rank,rank,prediction,pred_east,pred_north,distance_m,score,is_positive")?;
    let quote = |p: &Path| format!("\"{}\"", p.display().to_string().replace('"', "\"\""));
    for ((q, hits), pos) in queries.iter().zip(results).zip(positives) {
        let first = hits
            .iter()
            .position(|h| pos.binary_search(&h.index).is_ok())
            .map(|r| (r + 1).to_string());
        for (rank, h) in hits.iter().enumerate() {
            let d = &database[h.index];
            writeln!(
                out,
                "{},{},{},{},{},{},{},{},{},{:.2},{},{}",
                quote(&q.path),
                q.tag.east,
                q.tag.north,
                pos.len(),
                first.as_deref().unwrap_or(""),
                rank + 1,
                quote(&d.path),
                d.tag.east,
                d.tag.north,
                d.tag.distance(&q.tag),
                h.score,
                pos.binary_search(&h.index).is_ok()
            )?;
        }
    }
    out.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recall_on_a_hand_made_case() {
        // q0: positive at rank 1; q1: first positive at rank 3; q2: none retrieved; q3: no positives.
        let preds = vec![vec![4, 1, 2], vec![0, 5, 7], vec![1, 2, 3], vec![0, 1, 2]];
        let pos = vec![vec![4], vec![2, 7], vec![9], vec![]];
        let r = recall_at(&preds, &pos, &[1, 2, 3, 20]);
        assert_eq!(r, vec![25.0, 25.0, 50.0, 50.0]);
    }

    #[test]
    fn recall_lists_parse_and_refuse_junk() {
        assert_eq!(parse_recall_list("10, 1,5,5").unwrap(), vec![1, 5, 10]);
        assert!(parse_recall_list("1,0")
            .unwrap_err()
            .to_string()
            .contains("≥ 1"));
        assert!(parse_recall_list("1,x")
            .unwrap_err()
            .to_string()
            .contains("\"x\""));
        assert!(parse_recall_list("").is_err());
    }
}
