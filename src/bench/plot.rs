//! `vgloc bench plot`: recall against matching time per query, database memory as labels
//! (the thesis's Fig. 4.2), from one or more `vgloc bench index --json` reports, one panel
//! each. It took over from `bench/plot.py`, so that one SVG writer ([`super::svg`]) draws
//! every figure, these and `vgloc bench run`'s.

use super::svg::{figure, Chart, Point, Series};
use anyhow::{Context, Result};
use clap::Args;
use serde_json::Value;
use std::path::PathBuf;

/// `vgloc bench plot` arguments.
#[derive(Debug, Clone, Args)]
pub struct BenchPlotArgs {
    /// The SVG to write.
    #[arg(long, value_name = "OUT.svg")]
    pub out: PathBuf,
    /// Panel titles, one per report in order (default: `N × DIM (METRIC), k=K`).
    #[arg(long)]
    pub title: Vec<String>,
    /// `vgloc bench index --json` reports, one panel each.
    #[arg(required = true, value_name = "REPORT.json")]
    pub reports: Vec<PathBuf>,
}

/// One panel: a line per (engine, spec) over its knob values, fastest first; y is the
/// geographic Recall@1 when the report has positions, else the recall of the exact top-k.
pub fn chart(rep: &Value, title: String) -> Result<Chart> {
    let rows = rep["rows"].as_array().context("the report has no rows")?;
    let geo = rows.iter().any(|r| r["geo_recall_at_1"].is_number());
    let f = |r: &Value, k: &str| r[k].as_f64().unwrap_or(f64::NAN);
    // Both in percent: the geographic recall is written so, the top-k recall as a fraction.
    let y = |r: &Value| {
        if geo {
            f(r, "geo_recall_at_1")
        } else {
            100.0 * f(r, "recall_at_k")
        }
    };
    let mut specs: Vec<&str> = Vec::new();
    for r in rows {
        let s = r["spec"].as_str().unwrap_or_default();
        if !specs.contains(&s) {
            specs.push(s);
        }
    }
    let mut series = Vec::new();
    for spec in specs {
        for engine in ["vgloc", "faiss"] {
            let mut pts: Vec<&Value> = rows
                .iter()
                .filter(|r| r["spec"] == spec && r["engine"] == engine)
                .collect();
            pts.sort_by(|a, b| f(a, "ms_per_query").total_cmp(&f(b, "ms_per_query")));
            let points: Vec<Point> = pts
                .iter()
                .enumerate()
                .map(|(i, r)| Point {
                    x: f(r, "ms_per_query"),
                    y: y(r),
                    // The memory once per line, at its fastest point.
                    label: if i == 0 {
                        format!("{:.1} MB", f(r, "memory_bytes") / 1e6)
                    } else {
                        String::new()
                    },
                })
                .collect();
            if !points.is_empty() {
                let name = if engine == "faiss" { "FAISS" } else { engine };
                series.push(Series {
                    name: format!("{name} {spec}"),
                    points,
                });
            }
        }
    }
    Ok(Chart {
        title,
        x_label: format!(
            "matching time per query (ms, log), batch {}, {} threads",
            rep["batch"], rep["threads"]
        ),
        y_label: if geo {
            "geographic Recall@1 (%)".into()
        } else {
            format!("recall of exact top-{} (%)", rep["k"])
        },
        x_log: true,
        series,
    })
}

/// Runs `vgloc bench plot`.
pub fn run(a: BenchPlotArgs) -> Result<()> {
    let mut charts = Vec::new();
    for (i, path) in a.reports.iter().enumerate() {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let rep: Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let title = a.title.get(i).cloned().unwrap_or_else(|| {
            format!(
                "{} × {} ({}), k={}",
                rep["n"],
                rep["dim"],
                rep["metric"].as_str().unwrap_or_default(),
                rep["k"]
            )
        });
        charts.push(chart(&rep, title).with_context(|| path.display().to_string())?);
    }
    std::fs::write(&a.out, figure(&charts)).with_context(|| format!("writing {}", a.out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_per_engine_and_spec_fastest_first_with_its_memory() {
        let rep: Value = serde_json::json!({
            "n": 1000, "dim": 8, "metric": "ip", "k": 10, "batch": 100, "threads": 2,
            "rows": [
                {"engine": "vgloc", "spec": "IVF16,Flat", "ms_per_query": 0.2,
                 "recall_at_k": 0.9, "geo_recall_at_1": null, "memory_bytes": 40000},
                {"engine": "vgloc", "spec": "IVF16,Flat", "ms_per_query": 0.1,
                 "recall_at_k": 0.8, "geo_recall_at_1": null, "memory_bytes": 40000},
                {"engine": "faiss", "spec": "IVF16,Flat", "ms_per_query": 0.3,
                 "recall_at_k": 0.9, "geo_recall_at_1": null, "memory_bytes": 41000},
            ]
        });
        let c = chart(&rep, "t".into()).unwrap();
        assert_eq!(c.y_label, "recall of exact top-10 (%)");
        let names: Vec<&str> = c.series.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["vgloc IVF16,Flat", "FAISS IVF16,Flat"]);
        let v = &c.series[0].points;
        assert_eq!((v[0].x, v[0].y, v[0].label.as_str()), (0.1, 80.0, "0.0 MB"));
        assert_eq!((v[1].x, v[1].label.as_str()), (0.2, ""));
        assert!(figure(&[c]).starts_with("<svg"));
    }
}
