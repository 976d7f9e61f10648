//! `vgloc bench run --grid GRID.toml --out DIR`: every combination of models × aggregators
//! × PCA dims × index specs × test methods × datasets, one row each with its exact
//! configuration, the git commit and the machine, written as JSON, CSV, a Markdown table
//! and SVG figures. Rows are appended to `DIR/results.jsonl` as they finish, so an
//! interrupted run resumes where it stopped. A combination that cannot be built (a PCA
//! dimension above the number of database images, PQ with fewer than 256 training vectors)
//! is logged as skipped with the reason, and the run goes on.

use crate::aggregate::AggregatorSpec;
use crate::dataset::{load_images, ImageRecord, LoadOptions, Role};
use crate::eval::run::{evaluate_with_method, EvalOptions, Evaluation};
use crate::index::{Database, IndexOptions, IndexSpec, Metric, SearchParams};
use crate::model::ModelCard;
use crate::query::build::{build_database, BuildOptions};
use crate::query::extract::ExtractOptions;
use crate::query::test_time::{TestMethod, TestTimeOptions};
use crate::query::Pipeline;
use anyhow::{Context, Result};
use clap::Args;
use std::collections::HashSet;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

mod grid;
mod log;
mod plot;
mod report;
pub use grid::{Grid, ParsedGrid};
use log::{read_log, LogEntry};
pub use log::{Row, Skip};
use plot::{write_plots, Baseline};
use report::write_all;

/// `vgloc bench run` arguments.
#[derive(Debug, Clone, Args)]
pub struct BenchRunArgs {
    /// The grid (TOML; paths in it are relative to its folder).
    #[arg(long, value_name = "GRID.toml")]
    pub grid: PathBuf,
    /// Output folder: results.jsonl (resume log), results.json, results.csv, results.md, SVG figures.
    #[arg(long)]
    pub out: PathBuf,
}

fn command_line(cmd: &str, args: &[&str]) -> Option<String> {
    let out = std::process::Command::new(cmd).args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Host, CPU model, cores and OS, for the rows.
fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let host = command_line("uname", &["-n"]).unwrap_or_else(|| "unknown".into());
    format!(
        "{host} · {cpu} · {threads} threads · {}",
        std::env::consts::OS
    )
}

/// The resume log and what the run has gathered so far.
struct Runner<'g> {
    g: &'g ParsedGrid,
    log: File,
    rows: Vec<Row>,
    skips: Vec<Skip>,
    done: HashSet<String>,
    /// Keys of this grid: rows of the log outside it (an older grid's) are not reported.
    wanted: HashSet<String>,
    git: String,
    host: String,
    /// Combinations visited (done, skipped or run), for the progress lines.
    seen: usize,
}

/// One database build of the grid: dataset × model × aggregator × PCA dimension, shared by
/// its index specs and test methods.
struct Build<'a> {
    dataset: &'a str,
    model: &'a Path,
    card: &'a ModelCard,
    aggregator: &'a str,
    spec: AggregatorSpec,
    pca: usize,
}

impl Build<'_> {
    /// The resume key of one row (kept stable: older logs still resume).
    fn key(&self, spec: &IndexSpec, method: TestMethod, g: &Grid) -> String {
        let p = &self.card.preprocess;
        format!(
            "{}|{}|{}x{}|{}|pca{}|{spec}|{method}|w{}|s{}",
            self.dataset,
            self.card.name,
            p.height,
            p.width,
            self.aggregator,
            self.pca,
            g.majority_weight,
            g.seed
        )
    }
}

/// The error of `e` on one line, for the log and the tables.
fn one_line(e: &anyhow::Error) -> String {
    format!("{e:#}").replace('\n', " ")
}

impl Runner<'_> {
    fn append(&mut self, entry: &LogEntry) -> Result<()> {
        writeln!(self.log, "{}", serde_json::to_string(entry)?)?;
        self.log.flush()?;
        Ok(())
    }

    fn skip(&mut self, key: String, e: &anyhow::Error) -> Result<()> {
        self.seen += 1;
        let s = Skip {
            key,
            skipped: one_line(e),
        };
        eprintln!(
            "[{}/{}] skipped {}: {}",
            self.seen,
            self.g.total(),
            s.key,
            s.skipped
        );
        self.append(&LogEntry::Skip(s.clone()))?;
        self.done.insert(s.key.clone());
        self.skips.push(s);
        Ok(())
    }

    fn push(&mut self, row: Row) -> Result<()> {
        self.seen += 1;
        let n1 = self.g.grid.recall.iter().min().copied().unwrap_or(1);
        eprintln!(
            "[{}/{}] {}: R@{n1} {:.1}",
            self.seen,
            self.g.total(),
            row.key,
            row.recall_at.get(&n1.to_string()).copied().unwrap_or(0.0)
        );
        self.append(&LogEntry::Row(Box::new(row.clone())))?;
        self.done.insert(row.key.clone());
        self.rows.push(row);
        Ok(())
    }

    /// Runs every index spec × test method of `b` that is not in the log yet.
    fn run_build(
        &mut self,
        b: &Build<'_>,
        db_records: &[ImageRecord],
        queries: &[ImageRecord],
    ) -> Result<()> {
        let g = self.g;
        let combos: Vec<(IndexSpec, TestMethod, String)> = g
            .specs
            .iter()
            .flat_map(|s| g.methods.iter().map(move |&m| (*s, m)))
            .map(|(s, m)| (s, m, b.key(&s, m, &g.grid)))
            .inspect(|(_, _, k)| {
                self.wanted.insert(k.clone());
            })
            .filter(|(_, _, k)| !self.done.contains(k))
            .collect();
        let already = g.specs.len() * g.methods.len() - combos.len();
        self.seen += already;
        if combos.is_empty() {
            eprintln!(
                "[{}/{}] already done: {}|{}|{}|pca{}",
                self.seen,
                g.total(),
                b.dataset,
                b.card.name,
                b.aggregator,
                b.pca
            );
            return Ok(());
        }
        let t0 = Instant::now();
        let opts = BuildOptions {
            aggregator: b.spec.clone(),
            pca_dim: (b.pca > 0).then_some(b.pca),
            metric: Metric::InnerProduct,
            extract: ExtractOptions::default(),
        };
        let flat = match build_database(b.model, b.card.clone(), db_records.to_vec(), &opts) {
            Ok(f) => f,
            Err(e) => {
                for (_, _, key) in combos {
                    self.skip(key, &e)?;
                }
                return Ok(());
            }
        };
        let describe_db_s = t0.elapsed().as_secs_f64();
        let pipeline = Pipeline::open(flat.meta.pipeline.clone(), None)?;
        // Combos come spec by spec: one index per spec, shared by its methods.
        let mut current: Option<(IndexSpec, Result<Database>, f64)> = None;
        for (spec, method, key) in combos {
            if current.as_ref().is_none_or(|c| c.0 != spec) {
                let t1 = Instant::now();
                let io = IndexOptions {
                    spec,
                    shards: 1,
                    seed: g.grid.seed,
                };
                let db = Database::new(flat.meta.clone(), flat.descriptors())
                    .and_then(|d| d.with_index(&io));
                current = Some((spec, db, t1.elapsed().as_secs_f64()));
            }
            let (_, db, index_build_s) = current.as_ref().expect("set above");
            let db = match db {
                Ok(db) => db,
                Err(e) => {
                    self.skip(key, e)?;
                    continue;
                }
            };
            let eo = EvalOptions {
                threshold_m: g.grid.threshold_m,
                recall_at: g.grid.recall.clone(),
                extract: ExtractOptions::default(),
            };
            let tt = TestTimeOptions {
                method,
                majority_weight: g.grid.majority_weight,
            };
            let ev =
                evaluate_with_method(db, &pipeline, queries, &eo, &SearchParams::default(), &tt)
                    .with_context(|| format!("evaluating {key}"))?;
            let timing = (describe_db_s, *index_build_s);
            let row = self.row(b, key, spec, method, db, &ev, timing);
            self.push(row)?;
        }
        Ok(())
    }

    /// The row of one evaluation; `timing` = (describing the database, building the index).
    #[allow(clippy::too_many_arguments)]
    fn row(
        &self,
        b: &Build<'_>,
        key: String,
        spec: IndexSpec,
        method: TestMethod,
        db: &Database,
        ev: &Evaluation,
        timing: (f64, f64),
    ) -> Row {
        let (r, mr, g) = (&ev.report, &ev.method, &self.g.grid);
        Row {
            key,
            dataset: b.dataset.to_string(),
            model: b.card.name.clone(),
            // The database was opened with its pipeline above, so it decodes.
            model_sha256: crate::query::PipelineConfig::from_blob(&db.meta.pipeline)
                .map(|p| p.model.sha256)
                .unwrap_or_default(),
            input_size: mr.cost.input_size,
            aggregator: r.aggregator.clone(),
            pca_dim: b.pca,
            index_spec: spec.to_string(),
            test_method: method.to_string(),
            majority_weight: g.majority_weight,
            seed: g.seed,
            recall_at: r.recall_at.clone(),
            num_queries: r.num_queries,
            num_database: r.num_database,
            descriptor_dim: r.descriptor_dim,
            top1_median_m: mr.localization.top1_median_m,
            top1_p90_m: mr.localization.top1_p90_m,
            weighted_median_m: mr.localization.weighted_median_m,
            backbone_gflops: mr.cost.backbone_flops.map(|f| f as f64 / 1e9),
            query_gflops: mr.cost.query_flops_per_image.map(|f| f / 1e9),
            params: mr.cost.params,
            model_size_mb: mr.cost.model_size_mb,
            db_memory_bytes: r.db_memory_bytes,
            db_memory_estimate_bytes: mr.cost.db_memory_estimate_bytes,
            db_memory_payload_bytes: mr.cost.db_memory_payload_bytes,
            extraction_ms_per_image: r.extraction_ms_per_image,
            matching_ms_per_query: r.matching_ms_per_query,
            describe_db_s: timing.0,
            index_build_s: timing.1,
            git_commit: self.git.clone(),
            machine: self.host.clone(),
        }
    }
}

/// Runs `vgloc bench run`.
pub fn run(a: BenchRunArgs) -> Result<()> {
    let g = ParsedGrid::load(&a.grid)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let log_path = a.out.join("results.jsonl");
    let (rows, skips) = read_log(&log_path)?;
    let log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("opening {}", log_path.display()))?;
    let mut runner = Runner {
        g: &g,
        log,
        done: rows
            .iter()
            .map(|r| r.key.clone())
            .chain(skips.iter().map(|s| s.key.clone()))
            .collect(),
        rows,
        skips,
        wanted: HashSet::new(),
        git: command_line("git", &["describe", "--always", "--dirty"])
            .unwrap_or_else(|| "unknown".into()),
        host: machine(),
        seen: 0,
    };
    for ds in &g.grid.datasets {
        let root = g.resolve(&ds.root);
        let lo = LoadOptions::default();
        let db_records = load_images(&root, Role::Database, &lo)?;
        let queries = load_images(&root, Role::Queries, &lo)?;
        for m in &g.grid.models {
            let path = g.resolve(&m.path);
            let mut card = ModelCard::load_for(&path)?
                .with_context(|| format!("{} has no sidecar", path.display()))?;
            if let Some([h, w]) = m.resize {
                (card.preprocess.height, card.preprocess.width) = (h, w);
            }
            for (name, &kind) in g.grid.aggregators.iter().zip(&g.kinds) {
                for &pca in &g.grid.pca_dims {
                    let b = Build {
                        dataset: &ds.name,
                        model: &path,
                        card: &card,
                        aggregator: name,
                        spec: AggregatorSpec {
                            kind,
                            seed: g.grid.seed,
                            ..Default::default()
                        },
                        pca,
                    };
                    runner.run_build(&b, &db_records, &queries)?;
                }
            }
        }
    }
    let wanted = &runner.wanted;
    let rows: Vec<Row> = runner
        .rows
        .iter()
        .filter(|r| wanted.contains(&r.key))
        .cloned()
        .collect();
    let skips: Vec<Skip> = runner
        .skips
        .iter()
        .filter(|s| wanted.contains(&s.key))
        .cloned()
        .collect();
    let (rows, skips) = (&rows, &skips);
    let base = Baseline {
        spec: g.specs[0].to_string(),
        method: g.methods[0].to_string(),
        pca: g.grid.pca_dims[0],
    };
    let figures = write_plots(&a.out, rows, &g.grid.recall, &base)?;
    write_all(&a.out, rows, skips, &g.grid.recall, &figures)?;
    if !skips.is_empty() {
        eprintln!(
            "{} combinations skipped (reasons in results.md)",
            skips.len()
        );
    }
    outln!("{} rows → {}", rows.len(), a.out.display())?;
    Ok(())
}
