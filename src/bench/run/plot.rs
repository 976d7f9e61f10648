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

/// Recall@`n` of a row, if it was measured.
fn r_at(r: &Row, n: usize) -> Option<f64> {
    r.recall_at.get(&n.to_string()).copied()
}

/// How the figures name a row's backbone: once in the titles when every row has the same
/// one, else in every legend entry.
struct Naming {
    single: Option<String>,
}

impl Naming {
    fn new(rows: &[Row]) -> Self {
        let single = rows
            .first()
            .map(Self::model_of)
            .filter(|m| rows.iter().all(|r| Self::model_of(r) == *m));
        Naming { single }
    }

    fn model_of(r: &Row) -> String {
        format!("{} {}×{}", r.model, r.input_size[0], r.input_size[1])
    }

    /// The legend's prefix for `r`: its backbone, unless the titles carry it.
    fn model(&self, r: &Row) -> String {
        match &self.single {
            Some(_) => String::new(),
            None => Self::model_of(r) + " ",
        }
    }

    /// A panel title for dataset `ds`.
    fn title(&self, ds: &str) -> String {
        match &self.single {
            Some(m) => format!("{ds} · {m}"),
            None => ds.to_string(),
        }
    }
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
    let names = Naming::new(rows);
    let mut n_curves = Vec::new();
    let mut times = Vec::new();
    let mut dims = Vec::new();
    for ds in &datasets {
        let all: Vec<&Row> = rows.iter().filter(|r| r.dataset == *ds).collect();
        n_curves.push(recall_at_n(ds, &all, recall, base, &names));
        times.push(recall_vs_time(ds, &all, n1, base, &names));
        dims.push(recall_vs_dim(ds, &all, n1, base, &names));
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

/// Dataset `ds`'s Recall@N curves at the baseline spec and PCA, one per aggregator and
/// test method.
fn recall_at_n(ds: &str, all: &[&Row], recall: &[usize], base: &Baseline, names: &Naming) -> Chart {
    let sel: Vec<&Row> = all
        .iter()
        .copied()
        .filter(|r| r.index_spec == base.spec && r.pca_dim == base.pca)
        .collect();
    let mut series = Vec::new();
    for r in &sel {
        let name = format!("{}{} {}", names.model(r), r.aggregator, r.test_method);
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
    Chart {
        title: format!(
            "{}: Recall@N ({}, {})",
            names.title(ds),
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
    }
}

/// Dataset `ds`'s Recall@`n1` against matching time at the baseline test method, one
/// series per aggregator, each point an index labelled with its memory.
fn recall_vs_time(ds: &str, all: &[&Row], n1: usize, base: &Baseline, names: &Naming) -> Chart {
    let sel: Vec<&Row> = all
        .iter()
        .copied()
        .filter(|r| r.test_method == base.method)
        .collect();
    Chart {
        title: format!(
            "{}: R@{n1} vs matching time ({})",
            names.title(ds),
            base.method
        ),
        x_label: "matching time per query (ms, log)".into(),
        y_label: format!("Recall@{n1} (%)"),
        x_log: true,
        series: group(
            &sel,
            |r| format!("{}{}", names.model(r), r.aggregator),
            |r| {
                Some(Point {
                    x: r.matching_ms_per_query.max(1e-4),
                    y: r_at(r, n1)?,
                    label: format!("{} {:.2} MB", r.index_spec, r.db_memory_bytes as f64 / 1e6),
                })
            },
        ),
    }
}

/// Dataset `ds`'s Recall@`n1` against descriptor dimension at the baseline spec and test
/// method, one series per aggregator (PCA suffix dropped), each point a PCA dimension.
fn recall_vs_dim(ds: &str, all: &[&Row], n1: usize, base: &Baseline, names: &Naming) -> Chart {
    let sel: Vec<&Row> = all
        .iter()
        .copied()
        .filter(|r| r.test_method == base.method && r.index_spec == base.spec)
        .collect();
    Chart {
        title: format!(
            "{}: R@{n1} vs dimension ({}, {})",
            names.title(ds),
            base.spec,
            base.method
        ),
        x_label: "descriptor dimension (log)".into(),
        y_label: format!("Recall@{n1} (%)"),
        x_log: true,
        series: group(
            &sel,
            |r| format!("{}{}", names.model(r), base_aggregator(r)),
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
    }
}
