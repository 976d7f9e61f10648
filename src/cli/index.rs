//! `vgloc index`: describe a database folder and write the descriptor database.

use super::args::aggregator_spec;
pub use super::args::IndexArgs;
use crate::dataset::{load_images, Role};
use crate::index::{Database, IndexOptions, IndexSpec};
use crate::query::build::{build_database, BuildOptions};
use anyhow::{Context, Result};
use std::time::Instant;

/// Runs `vgloc index`.
pub fn run(a: IndexArgs) -> Result<Database> {
    if a.seq.wanted()? {
        anyhow::ensure!(
            !crate::index::is_milvus(&a.out),
            "a sequence database is a file: Milvus holds single-image databases only"
        );
        return super::seq::run_index(a);
    }
    // Parsed before any image is described, so that a typo fails at once.
    let index = IndexOptions {
        spec: a.index.parse::<IndexSpec>()?,
        shards: a.shards,
        seed: a.aggregator.seed,
    };
    anyhow::ensure!(a.shards >= 1, "--shards must be at least 1");
    let card = a.preprocess.card_for(&a.model)?;
    let records = load_images(&a.database, Role::Database, &a.dataset.load())?;
    let opts = BuildOptions {
        aggregator: aggregator_spec(&a.aggregator, a.head.as_deref(), &a.model, &card)?,
        pca_dim: a.aggregator.pca,
        metric: a.metric,
        extract: a.dataset.extract("")?,
    };
    let t = Instant::now();
    let db = build_database(&a.model, card, records, &opts)?.with_index(&index)?;
    if crate::index::is_milvus(&a.out) {
        super::push::save_to_engine(&db, &a.out)?;
    } else {
        db.save(&a.out)
            .with_context(|| format!("saving {}", a.out.display()))?;
        super::seq::remove_stale_sidecar(&a.out);
    }
    eprintln!(
        "indexed {} images (dim {}, index {}, {} shard(s), {:.2} MB) in {:.1} s → {}",
        db.len(),
        db.meta.dim,
        db.index_type(),
        db.shards(),
        db.memory_bytes() as f64 / 1e6,
        t.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(db)
}
