//! The grid file of `vgloc bench run`: what to combine, parsed and checked before any work.

use crate::aggregate::AggregatorKind;
use crate::index::IndexSpec;
use crate::query::test_time::{TestMethod, DEFAULT_MAJORITY_WEIGHT};
use anyhow::{ensure, Context, Result};
use serde::Deserialize;
use std::path::{Path, PathBuf};

/// A backbone of the grid.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridModel {
    /// ONNX file with its sidecar.
    pub path: PathBuf,
    /// Input size `[H, W]` overriding the sidecar's.
    pub resize: Option<[usize; 2]>,
}

/// A dataset of the grid: a folder with `database/` and `queries/` (or a dataset root).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridDataset {
    /// Name in the tables and plots.
    pub name: String,
    /// The folder.
    pub root: PathBuf,
}

fn default_aggregators() -> Vec<String> {
    vec!["gem".into()]
}
fn default_pca() -> Vec<usize> {
    vec![0]
}
fn default_specs() -> Vec<String> {
    vec!["Flat".into()]
}
fn default_methods() -> Vec<String> {
    vec!["hard_resize".into()]
}
fn default_recall() -> Vec<usize> {
    vec![1, 5, 10, 20]
}
fn default_threshold() -> f64 {
    25.0
}
fn default_weight() -> f32 {
    DEFAULT_MAJORITY_WEIGHT
}

/// The grid file.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Grid {
    /// Backbones.
    pub models: Vec<GridModel>,
    /// Datasets.
    pub datasets: Vec<GridDataset>,
    /// Aggregators (`gem`, `netvlad`, ...), DVGB defaults otherwise.
    #[serde(default = "default_aggregators")]
    pub aggregators: Vec<String>,
    /// Index specs (`Flat`, `IVF64,Flat`, `PQ16`, `HNSW32`, ...), trained on the database.
    #[serde(default = "default_specs")]
    pub index_specs: Vec<String>,
    /// PCA output dimensions; 0 = no PCA.
    #[serde(default = "default_pca")]
    pub pca_dims: Vec<usize>,
    /// Test-time methods.
    #[serde(default = "default_methods")]
    pub test_methods: Vec<String>,
    /// N values of Recall@N.
    #[serde(default = "default_recall")]
    pub recall: Vec<usize>,
    /// Positive radius in metres.
    #[serde(default = "default_threshold")]
    pub threshold_m: f64,
    /// Weight of majority voting.
    #[serde(default = "default_weight")]
    pub majority_weight: f32,
    /// Seed of NetVLAD's sampling and k-means.
    #[serde(default)]
    pub seed: u64,
}

/// A grid with its names parsed: what the run loops over.
pub struct ParsedGrid {
    /// The file as written.
    pub grid: Grid,
    /// Folder the grid's relative paths start from.
    pub base: PathBuf,
    /// `grid.aggregators`, parsed (same order).
    pub kinds: Vec<AggregatorKind>,
    /// `grid.index_specs`, parsed.
    pub specs: Vec<IndexSpec>,
    /// `grid.test_methods`, parsed.
    pub methods: Vec<TestMethod>,
}

/// Every entry of a list must be given once: a repeated one would be run and drawn twice.
fn check_unique<T: PartialEq + std::fmt::Debug>(what: &str, v: &[T]) -> Result<()> {
    ensure!(!v.is_empty(), "{what} must not be empty");
    for (i, x) in v.iter().enumerate() {
        ensure!(!v[..i].contains(x), "{what} lists {x:?} twice");
    }
    Ok(())
}

impl ParsedGrid {
    /// Reads and checks `path`; every name is parsed here so that a typo fails at once.
    pub fn load(path: &Path) -> Result<ParsedGrid> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let grid: Grid =
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let ctx = |what: &str| format!("{}: {what}", path.display());
        let methods = grid
            .test_methods
            .iter()
            .map(|m| m.parse())
            .collect::<Result<Vec<TestMethod>>>()
            .with_context(|| ctx("test_methods"))?;
        let kinds = grid
            .aggregators
            .iter()
            .map(|k| {
                k.parse::<AggregatorKind>()
                    .map_err(|e| anyhow::anyhow!("aggregator {k:?}: {e}"))
            })
            .collect::<Result<Vec<_>>>()
            .with_context(|| ctx("aggregators"))?;
        let specs = grid
            .index_specs
            .iter()
            .map(|s| s.parse())
            .collect::<Result<Vec<IndexSpec>>>()
            .with_context(|| ctx("index_specs"))?;
        ensure!(
            !grid.models.is_empty(),
            "{}",
            ctx("models must not be empty")
        );
        let names: Vec<&str> = grid.datasets.iter().map(|d| d.name.as_str()).collect();
        check_unique("datasets (names)", &names)?;
        check_unique("aggregators", &grid.aggregators)?;
        check_unique("index_specs", &specs)?;
        check_unique("pca_dims", &grid.pca_dims)?;
        check_unique("test_methods", &methods)?;
        check_unique("recall", &grid.recall)?;
        ensure!(!grid.recall.contains(&0), "recall values must be ≥ 1");
        ensure!(
            grid.threshold_m.is_finite() && grid.threshold_m > 0.0,
            "threshold_m must be a positive number of metres"
        );
        ensure!(
            grid.majority_weight.is_finite() && grid.majority_weight >= 0.0,
            "majority_weight must be ≥ 0"
        );
        Ok(ParsedGrid {
            base: path.parent().unwrap_or(Path::new(".")).to_path_buf(),
            grid,
            kinds,
            specs,
            methods,
        })
    }

    /// `p` as given when absolute, else relative to the grid's folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            self.base.join(p)
        }
    }

    /// Rows the grid asks for.
    pub fn total(&self) -> usize {
        let g = &self.grid;
        g.datasets.len()
            * g.models.len()
            * self.kinds.len()
            * g.pca_dims.len()
            * self.specs.len()
            * self.methods.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str) -> Result<ParsedGrid> {
        let dir = std::env::temp_dir().join(format!("vgloc-grid-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let p = dir.join(format!("g{n}.toml"));
        std::fs::write(&p, text)?;
        ParsedGrid::load(&p)
    }

    const BASE: &str =
        "models = [{ path = \"m.onnx\" }]\ndatasets = [{ name = \"a\", root = \"d\" }]\n";

    #[test]
    fn defaults_and_relative_paths() {
        let g = load(BASE).unwrap();
        assert_eq!(g.total(), 1);
        assert_eq!(g.methods, vec![TestMethod::HardResize]);
        assert!(g.resolve(Path::new("d")).ends_with("d"));
        assert!(g.resolve(Path::new("d")).starts_with(&g.base));
        assert_eq!(g.resolve(Path::new("/x/y")), PathBuf::from("/x/y"));
    }

    #[test]
    fn typos_and_repeats_are_refused() {
        for (extra, needle) in [
            ("test_methods = [\"five_crop\"]", "test_methods"),
            ("index_specs = [\"IVF,Flat\"]", "index_specs"),
            ("aggregators = [\"gem\", \"gem\"]", "twice"),
            ("pca_dims = [0, 64, 64]", "twice"),
            ("recall = [0, 1]", "≥ 1"),
            ("threshold_m = -3.0", "threshold_m"),
            ("colour = 1", "colour"),
        ] {
            let e = load(&format!("{BASE}{extra}\n")).err().expect(extra);
            assert!(format!("{e:#}").contains(needle), "{extra}: {e:#}");
        }
    }
}
