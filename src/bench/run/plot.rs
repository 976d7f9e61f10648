//! The SVG figures of `vgloc bench run`, one panel per dataset: Recall@N curves, recall vs
//! matching time with database memory as labels (the thesis's Fig. 4.2), and recall vs
//! descriptor dimension (PCA).

use super::log::Row;
use crate::bench::svg::{figure, Chart, Point, Series};
use anyhow::Result;
use std::path::Path;

/// Which slice of the grid a figure holds fixed: the first spec, method and PCA dim listed.
pub struct Baseline {
    /// Index spec of the Recall@N and dimension figures.
    pub spec: String,
    /// Test method of the time and dimension figures.
    pub method: String,
    /// PCA dim of the Recall@N figure.
    pub pca: usize,
}

/// Rows grouped into series by `name`, in order of first appearance.
fn group(
    rows: &[&Row],
    name: impl Fn(&Row) -> String,
    point: impl Fn(&Row) -> Option<Point>,
) -> Vec<Series> {
    let mut out: Vec<Series> = Vec::new();
    for r in rows {
        let Some(p) = point(r) else { continue };
        let n = name(r);
        match out.iter_mut().find(|s| s.name == n) {
            Some(s) => s.points.push(p),
            None => out.push(Series {
                name: n,
                points: vec![p],
            }),
        }
    }
    out
}

/// The aggregator without its PCA suffix (the dimension figure's x axis carries PCA).
fn base_aggregator(r: &Row) -> &str {
    r.aggregator
        .split(" + pca(")
        .next()
        .unwrap_or(&r.aggregator)
}

/// Writes `recall-at-n.svg`, `recall-vs-time.svg` and `recall-vs-dim.svg` into `dir` and
/// returns their file names.
pub fn write_plots(
    dir: &Path,
    rows: &[Row],
    recall: &[usize],
    base: &Baseline,
) -> Result<Vec<&'static str>> {
    let mut datasets: Vec<&str> = Vec::new();
    for r in rows {
        if !datasets.contains(&r.dataset.as_str()) {
            datasets.push(&r.dataset);
        }
    }
    let n1 = recall.iter().copied().min().unwrap_or(1);
    let r_at = |r: &Row, n: usize| r.recall_at.get(&n.to_string()).copied();
    let of = |ds: &str| -> Vec<&Row> { rows.iter().filter(|r| r.dataset == ds).collect() };
    let model_of = |r: &Row| format!("{} {}×{}", r.model, r.input_size[0], r.input_size[1]);
    // One backbone: named once in the titles rather than in every legend entry.
    let single = rows
        .first()
        .map(model_of)
        .filter(|m| rows.iter().all(|r| model_of(r) == *m));
    let model = |r: &Row| match &single {
        Some(_) => String::new(),
        None => model_of(r) + " ",
    };
    let ds_title = |ds: &str| match &single {
        Some(m) => format!("{ds} · {m}"),
        None => ds.to_string(),
    };
    let mut n_curves = Vec::new();
    let mut times = Vec::new();
    let mut dims = Vec::new();
    for ds in &datasets {
        let all = of(ds);
        let sel: Vec<&Row> = all
            .iter()
            .copied()
            .filter(|r| r.index_spec == base.spec && r.pca_dim == base.pca)
            .collect();
        let mut series = Vec::new();
        for r in &sel {
            let name = format!("{}{} {}", model(r), r.aggregator, r.test_method);
            let points = recall
                .iter()
                .filter_map(|&n| {
                    r_at(r, n).map(|y| Point {
                        x: n as f64,
                        y,
                        label: String::new(),
                    })
                })
                .collect();
            series.push(Series { name, points });
        }
        n_curves.push(Chart {
            title: format!(
                "{}: Recall@N ({}, {})",
                ds_title(ds),
                base.spec,
                if base.pca == 0 {
                    "no PCA".into()
                } else {
                    format!("PCA {}", base.pca)
                }
            ),
            x_label: "N".into(),
            y_label: "Recall@N (%)".into(),
            x_log: false,
            series,
        });
        let sel: Vec<&Row> = all
            .iter()
            .copied()
            .filter(|r| r.test_method == base.method)
            .collect();
        times.push(Chart {
            title: format!(
                "{}: R@{n1} vs matching time ({})",
                ds_title(ds),
                base.method
            ),
            x_label: "matching time per query (ms, log)".into(),
            y_label: format!("Recall@{n1} (%)"),
            x_log: true,
            series: group(
                &sel,
                |r| format!("{}{}", model(r), r.aggregator),
                |r| {
                    Some(Point {
                        x: r.matching_ms_per_query.max(1e-4),
                        y: r_at(r, n1)?,
                        label: format!("{} {:.2} MB", r.index_spec, r.db_memory_bytes as f64 / 1e6),
                    })
                },
            ),
        });
        let sel: Vec<&Row> = all
            .iter()
            .copied()
            .filter(|r| r.test_method == base.method && r.index_spec == base.spec)
            .collect();
        dims.push(Chart {
            title: format!(
                "{}: R@{n1} vs dimension ({}, {})",
                ds_title(ds),
                base.spec,
                base.method
            ),
            x_label: "descriptor dimension (log)".into(),
            y_label: format!("Recall@{n1} (%)"),
            x_log: true,
            series: group(
                &sel,
                |r| format!("{}{}", model(r), base_aggregator(r)),
                |r| {
                    Some(Point {
                        x: r.descriptor_dim as f64,
                        y: r_at(r, n1)?,
                        label: if r.pca_dim == 0 {
                            "full".into()
                        } else {
                            format!("PCA {}", r.pca_dim)
                        },
                    })
                },
            ),
        });
    }
    let files = [
        ("recall-at-n.svg", n_curves),
        ("recall-vs-time.svg", times),
        ("recall-vs-dim.svg", dims),
    ];
    let mut names = Vec::new();
    for (name, charts) in files {
        std::fs::write(dir.join(name), figure(&charts))?;
        names.push(name);
    }
    Ok(names)
}
