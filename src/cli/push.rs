//! `vgloc push` (copy a database file into Milvus) and the Milvus side of `vgloc index
//! --out milvus://...` and `vgloc add --db milvus://...`.

use super::db::{describe_new, new_images, AddArgs};
use crate::index::{open_store, push_to, Database, IndexSpec};
use anyhow::Result;
use clap::Args;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// `vgloc push` arguments.
#[derive(Debug, Clone, Args)]
pub struct PushArgs {
    /// Database file to copy.
    #[arg(long)]
    pub db: PathBuf,
    /// Target collection, `milvus://HOST:PORT/COLLECTION`.
    #[arg(long, value_name = "URL")]
    pub to: PathBuf,
    /// Milvus index to build (Flat, IVF{nlist},Flat, IVF{nlist},PQ{M}, HNSW{M}; default:
    /// the file's own spec).
    #[arg(long = "index", value_name = "SPEC")]
    pub index: Option<String>,
    /// Drop and rewrite the collection when it exists.
    #[arg(long)]
    pub replace: bool,
}

/// Runs `vgloc push`.
pub fn run_push(a: PushArgs) -> Result<()> {
    let spec = a
        .index
        .as_deref()
        .map(str::parse::<IndexSpec>)
        .transpose()?;
    let t = Instant::now();
    let db = Database::load(&a.db)?;
    let store = push_to(&db, &a.to, spec, a.replace)?;
    eprintln!(
        "pushed {} images (dim {}, index {}) from {} in {:.1} s → {}",
        db.len(),
        db.meta.dim,
        store.facts().index_type,
        a.db.display(),
        t.elapsed().as_secs_f64(),
        a.to.display()
    );
    Ok(())
}

/// `vgloc index --out milvus://...`: the freshly built database goes to the collection
/// (rewritten when it exists, as a file would be).
pub fn save_to_engine(db: &Database, out: &Path) -> Result<()> {
    push_to(db, out, None, true).map(|_| ())
}

/// `vgloc add --db milvus://...`: describes the new images with the collection's pipeline
/// and inserts them (images whose path is already there are skipped).
pub fn run_add_remote(a: AddArgs) -> Result<()> {
    anyhow::ensure!(
        a.out.is_none(),
        "--out does not apply to a Milvus database (inserts are written through)"
    );
    let t = Instant::now();
    let mut store = open_store(&a.db)?;
    let existing = store.all_records()?;
    let known: HashSet<&Path> = existing.iter().map(|(_, r)| r.path.as_path()).collect();
    let records = new_images(&a, &known)?;
    if !records.is_empty() {
        let desc = describe_new(&a, store.facts().pipeline, &records)?;
        store.add(records.clone(), &desc)?;
    }
    eprintln!(
        "added {} images to {} in {:.1} s",
        records.len(),
        a.db.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}
