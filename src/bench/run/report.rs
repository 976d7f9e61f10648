//! The files of `vgloc bench run`: all rows as JSON, CSV and a Markdown table.

use super::log::{Row, Skip};
use anyhow::Result;
use std::path::Path;

fn opt(v: Option<f64>, digits: usize) -> String {
    v.map_or(String::new(), |v| format!("{v:.digits$}"))
}

/// Writes `results.json`, `results.csv` and `results.md` (all rows, in run order; the
/// skipped combinations and the `figures` at the end of the Markdown).
pub(super) fn write_all(
    dir: &Path,
    rows: &[Row],
    skips: &[Skip],
    recall: &[usize],
    figures: &[&str],
) -> Result<()> {
    std::fs::write(
        dir.join("results.json"),
        serde_json::to_string_pretty(rows)? + "\n",
    )?;
    std::fs::write(dir.join("results.csv"), csv(rows, recall))?;
    std::fs::write(
        dir.join("results.md"),
        markdown(rows, skips, recall, figures),
    )?;
    Ok(())
}

fn r_at(r: &Row, n: usize) -> Option<f64> {
    r.recall_at.get(&n.to_string()).copied()
}

/// `results.csv`: one line per row, every figure.
fn csv(rows: &[Row], recall: &[usize]) -> String {
    let mut csv = String::from(
        "dataset,model,input_h,input_w,aggregator,pca_dim,index_spec,test_method,majority_weight,",
    );
    csv += &recall.iter().map(|n| format!("R@{n},")).collect::<String>();
    csv += "top1_median_m,top1_p90_m,weighted_median_m,descriptor_dim,backbone_gflops,query_gflops,params,model_size_mb,db_memory_bytes,db_memory_payload_bytes,db_memory_estimate_bytes,extraction_ms_per_image,matching_ms_per_query,describe_db_s,index_build_s,num_queries,num_database,model_sha256,git_commit,machine\n";
    let q = |s: &str| format!("\"{}\"", s.replace('"', "\"\""));
    for r in rows {
        csv += &format!(
            "{},{},{},{},{},{},{},{},{},",
            q(&r.dataset),
            q(&r.model),
            r.input_size[0],
            r.input_size[1],
            q(&r.aggregator),
            r.pca_dim,
            q(&r.index_spec),
            r.test_method,
            r.majority_weight
        );
        csv += &recall
            .iter()
            .map(|&n| opt(r_at(r, n), 2) + ",")
            .collect::<String>();
        csv += &format!(
            "{},{},{},{},{},{},{},{},{},{},{},{:.3},{:.4},{:.2},{:.2},{},{},{},{},{}\n",
            opt(r.top1_median_m, 2),
            opt(r.top1_p90_m, 2),
            opt(r.weighted_median_m, 2),
            r.descriptor_dim,
            opt(r.backbone_gflops, 4),
            opt(r.query_gflops, 4),
            r.params.map_or(String::new(), |p| p.to_string()),
            opt(r.model_size_mb, 3),
            r.db_memory_bytes,
            r.db_memory_payload_bytes,
            r.db_memory_estimate_bytes,
            r.extraction_ms_per_image,
            r.matching_ms_per_query,
            r.describe_db_s,
            r.index_build_s,
            r.num_queries,
            r.num_database,
            r.model_sha256,
            q(&r.git_commit),
            q(&r.machine)
        );
    }
    csv
}

/// `results.md`: the table, the commit and machine, the skipped combinations and the figures.
fn markdown(rows: &[Row], skips: &[Skip], recall: &[usize], figures: &[&str]) -> String {
    let mut md = String::from("| dataset | model | aggregator | index | method | dim |");
    md += &recall
        .iter()
        .map(|n| format!(" R@{n} |"))
        .collect::<String>();
    md += " median err (m) | p90 err (m) | GFLOPs/query | params (M) | size (MB) | DB MB = codes + index (N×d×4) | extract (ms/img) | match (ms/q) |\n|";
    md += &"---|".repeat(6 + recall.len() + 8);
    md += "\n";
    for r in rows {
        md += &format!(
            "| {} | {} {}×{} | {} | {} | {} | {} |",
            r.dataset,
            r.model,
            r.input_size[0],
            r.input_size[1],
            r.aggregator,
            r.index_spec,
            r.test_method,
            r.descriptor_dim
        );
        md += &recall
            .iter()
            .map(|&n| format!(" {} |", opt(r_at(r, n), 1)))
            .collect::<String>();
        md += &format!(
            " {} | {} | {} | {} | {} | {:.3} = {:.3} + {:.3} ({:.3}) | {:.1} | {:.3} |\n",
            opt(r.top1_median_m, 1),
            opt(r.top1_p90_m, 1),
            opt(r.query_gflops, 3),
            opt(r.params.map(|p| p as f64 / 1e6), 2),
            opt(r.model_size_mb, 2),
            r.db_memory_bytes as f64 / 1e6,
            r.db_memory_payload_bytes as f64 / 1e6,
            r.db_memory_bytes.saturating_sub(r.db_memory_payload_bytes) as f64 / 1e6,
            r.db_memory_estimate_bytes as f64 / 1e6,
            r.extraction_ms_per_image,
            r.matching_ms_per_query
        );
    }
    if let Some(r) = rows.first() {
        md += &format!("\ncommit `{}` · {}\n", r.git_commit, r.machine);
    }
    if !skips.is_empty() {
        md += "\nSkipped (could not be built):\n\n";
        for s in skips {
            md += &format!("* `{}`: {}\n", s.key, s.skipped);
        }
    }
    if !figures.is_empty() {
        md += "\n";
        for f in figures {
            md += &format!("![{}]({f})\n", f.trim_end_matches(".svg"));
        }
    }
    md
}
