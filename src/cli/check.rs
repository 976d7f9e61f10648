//! `vgloc check`: the rows of a database whose geotags break the rules of
//! [`crate::dataset::GeoTag::check`] (written by a version before them), listed, and a copy
//! of the database without them.

use crate::dataset::bad_rows;
use crate::index::{is_milvus, open_store, Database, DbMeta, IndexOptions};
use anyhow::{bail, ensure, Context, Result};
use clap::Args;
use std::collections::HashSet;
use std::path::PathBuf;

/// `vgloc check` arguments.
#[derive(Debug, Clone, Args)]
pub struct CheckArgs {
    /// Database to check: a file, or `milvus://HOST:PORT/COLLECTION` (listed only).
    #[arg(long)]
    pub db: PathBuf,
    /// Write a copy without the bad rows here (a database file; its index is rebuilt with
    /// the same spec from the stored vectors, which are reconstructions for PQ indexes).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// Runs `vgloc check`: prints `row,path,field,value,rule` per bad row. Exits with an error
/// when there are bad rows and no `--out`, so that scripts notice.
pub fn run(a: CheckArgs) -> Result<()> {
    let store = open_store(&a.db)?;
    let records = store.all_records()?;
    let bad = bad_rows(records.iter().map(|(id, r)| (*id, r)));
    println!("row,path,field,value,rule");
    let path_of: std::collections::HashMap<u64, String> = records
        .iter()
        .map(|(id, r)| (*id, r.path.display().to_string()))
        .collect();
    for (id, e) in &bad {
        println!(
            "{id},{},{},{},{:?}",
            path_of.get(id).map_or("", String::as_str),
            e.field,
            e.value,
            e.rule
        );
    }
    eprintln!(
        "{}: {} rows, {} with a geotag no database should hold",
        a.db.display(),
        records.len(),
        bad.len()
    );
    let Some(out) = a.out else {
        if !bad.is_empty() {
            bail!(
                "{} bad rows; --out FILE writes a copy of the database without them",
                bad.len()
            );
        }
        return Ok(());
    };
    ensure!(
        !is_milvus(&a.db),
        "--out copies database files; for a Milvus collection, `vgloc push` a checked file"
    );
    // The file is in RAM already: no second read.
    let db = store.as_in_ram().context("a database file opens in RAM")?;
    let drop_rows: HashSet<usize> = bad.iter().map(|(id, _)| *id as usize).collect();
    ensure!(
        drop_rows.len() < db.len(),
        "every row of {} is bad: nothing would be left",
        a.db.display()
    );
    let copy = without_rows(db, &drop_rows)?;
    copy.save(&out)?;
    eprintln!(
        "wrote {} ({} rows, {} left out)",
        out.display(),
        copy.len(),
        drop_rows.len()
    );
    Ok(())
}

/// `db` without the rows in `drop_rows`, under the same index spec and shard count.
fn without_rows(db: &Database, drop_rows: &HashSet<usize>) -> Result<Database> {
    let dim = db.meta.dim;
    let vectors = db.descriptors();
    let keep: Vec<usize> = (0..db.len()).filter(|i| !drop_rows.contains(i)).collect();
    let meta = DbMeta {
        records: keep.iter().map(|&i| db.meta.records[i].clone()).collect(),
        ..db.meta.clone()
    };
    let data: Vec<f32> = keep
        .iter()
        .flat_map(|&i| vectors[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    let opts = IndexOptions {
        spec: db
            .index_type()
            .parse()
            .context("the database's index spec")?,
        shards: db.shards(),
        seed: 0,
    };
    Database::build(meta, data, &opts).context("rebuilding the index without the bad rows")
}
