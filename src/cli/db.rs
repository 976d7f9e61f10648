//! `vgloc add` (online updates of a database file) and `vgloc export` (descriptors as
//! `.npy` plus a metadata CSV, for the Python tools).

use super::args::DatasetArgs;
use crate::dataset::{load_images, ImageRecord, Role};
use crate::index::{npy, Database};
use crate::query::{IntoPipelineConfig, Pipeline};
use anyhow::{Context, Result};
use clap::Args;
use std::collections::HashSet;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `vgloc add` arguments.
#[derive(Debug, Clone, Args)]
pub struct AddArgs {
    /// Database to extend: a file, or `milvus://HOST:PORT/COLLECTION` (written through).
    #[arg(long)]
    pub db: PathBuf,
    /// New images: a dataset root, a split folder or a bare folder of geotagged names.
    #[arg(long)]
    pub images: PathBuf,
    /// Where to write the extended database (default: replace --db, atomically).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Use this model file instead of the path recorded in the database (same hash required).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub dataset: DatasetArgs,
}

/// The images of `a.images` whose path is not in `known` (the database's), saying how many
/// were skipped.
pub(super) fn new_images(a: &AddArgs, known: &HashSet<&Path>) -> Result<Vec<ImageRecord>> {
    let all = load_images(&a.images, Role::Database, &a.dataset.load())?;
    let total = all.len();
    let records: Vec<ImageRecord> = all
        .into_iter()
        .filter(|r| !known.contains(r.path.as_path()))
        .collect();
    if records.len() < total {
        eprintln!(
            "skipping {} images already in the database",
            total - records.len()
        );
    }
    Ok(records)
}

/// Descriptors of `records` by the database's `pipeline` (with `a`'s model override and
/// runtime).
pub(super) fn describe_new(
    a: &AddArgs,
    pipeline: impl IntoPipelineConfig,
    records: &[ImageRecord],
) -> Result<Vec<f32>> {
    let eo = a.dataset.extract("new images")?;
    let pipeline = Pipeline::open_with(pipeline, a.model.as_deref(), &eo.runtime)?;
    let paths: Vec<PathBuf> = records.iter().map(|r| r.path.clone()).collect();
    pipeline.describe_paths(&paths, &eo)
}

/// Runs `vgloc add`: describes the new images with the database's own pipeline and adds
/// them to its index without retraining. Images whose path is already in the database are
/// skipped.
pub fn run_add(a: AddArgs) -> Result<Database> {
    let t = Instant::now();
    let mut db = Database::load(&a.db)?;
    let known: HashSet<&Path> = db.meta.records.iter().map(|r| r.path.as_path()).collect();
    let records = new_images(&a, &known)?;
    if !records.is_empty() {
        let desc = describe_new(&a, db.meta.pipeline.clone(), &records)?;
        db.add(records.clone(), &desc)?;
    }
    let out = a.out.as_ref().unwrap_or(&a.db);
    db.save(out)
        .with_context(|| format!("saving {}", out.display()))?;
    eprintln!(
        "added {} images to {} ({}, now {} images, {:.2} MB) in {:.1} s → {}",
        records.len(),
        a.db.display(),
        db.index_type(),
        db.len(),
        db.memory_bytes() as f64 / 1e6,
        t.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(db)
}

/// `vgloc export` arguments.
#[derive(Debug, Clone, Args)]
pub struct ExportArgs {
    /// Database file.
    #[arg(long)]
    pub db: PathBuf,
    /// Also describe these query images with the database's pipeline.
    #[arg(long)]
    pub queries: Option<PathBuf>,
    /// Output folder: database.npy + database.csv (and queries.npy + queries.csv).
    #[arg(long)]
    pub out: PathBuf,
    /// Use this model file instead of the path recorded in the database (same hash required).
    #[arg(long)]
    pub model: Option<PathBuf>,
    #[command(flatten)]
    pub dataset: DatasetArgs,
}

/// Runs `vgloc export`.
pub fn run_export(a: ExportArgs) -> Result<()> {
    let db = Database::load(&a.db)?;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    if !db.descriptors_exact() {
        eprintln!(
            "warning: {} stores PQ codes; database.npy holds their reconstructions, not the original descriptors",
            db.index_type()
        );
    }
    let dim = db.meta.dim;
    npy::write_f32(
        &a.out.join("database.npy"),
        &db.descriptors(),
        db.len(),
        dim,
    )?;
    write_csv(&a.out.join("database.csv"), &db.meta.records)?;
    eprintln!(
        "wrote {} database descriptors (dim {dim}) to {}",
        db.len(),
        a.out.display()
    );
    if let Some(dir) = &a.queries {
        let queries = load_images(dir, Role::Queries, &a.dataset.load())?;
        let eo = a.dataset.extract("queries")?;
        let pipeline =
            Pipeline::open_with(db.meta.pipeline.clone(), a.model.as_deref(), &eo.runtime)?;
        let paths: Vec<PathBuf> = queries.iter().map(|r| r.path.clone()).collect();
        let desc = pipeline.describe_paths(&paths, &eo)?;
        npy::write_f32(&a.out.join("queries.npy"), &desc, queries.len(), dim)?;
        write_csv(&a.out.join("queries.csv"), &queries)?;
        eprintln!(
            "wrote {} query descriptors to {}",
            queries.len(),
            a.out.display()
        );
    }
    Ok(())
}

/// `index,path,utm_east,utm_north,utm_zone,lat,lon`, one row per record in row order.
pub fn write_csv(path: &Path, records: &[ImageRecord]) -> Result<()> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    );
    writeln!(f, "index,path,utm_east,utm_north,utm_zone,lat,lon")?;
    let opt = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
    for (i, r) in records.iter().enumerate() {
        writeln!(
            f,
            "{i},{},{},{},{},{},{}",
            csv_field(&r.path.to_string_lossy()),
            r.tag.east,
            r.tag.north,
            r.tag.zone.map_or(String::new(), |z| z.to_string()),
            opt(r.tag.lat),
            opt(r.tag.lon)
        )?;
    }
    f.flush()
        .with_context(|| format!("writing {}", path.display()))
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}
