//! A training job's splits from the dataset's standard layout, cut into units (images or
//! sequences) with their cached maps.

use anyhow::{bail, Result};
use std::path::{Path, PathBuf};

use super::cache::MapCache;
use super::sequences;
use super::units::SplitMaps;
use super::TrainJob;
use crate::dataset::{load_images, LoadOptions, Role};

/// Reads a split's database and queries (both must exist in the standard layout).
pub(super) fn load_split(
    root: &Path,
    split: &str,
    skip_bad_names: bool,
) -> Result<(
    Vec<crate::dataset::ImageRecord>,
    Vec<crate::dataset::ImageRecord>,
)> {
    let dir = root.join("images").join(split);
    for role in ["database", "queries"] {
        if !dir.join(role).is_dir() {
            bail!(
                "training needs train and val splits in the standard layout \
                 (ROOT/images/{{train,val}}/{{database,queries}}); {} is missing \
                 (`vgloc synth --splits train,val,test` writes them)",
                dir.join(role).display()
            );
        }
    }
    let opts = LoadOptions {
        split: split.into(),
        skip_bad_names,
    };
    Ok((
        load_images(root, Role::Database, &opts)?,
        load_images(root, Role::Queries, &opts)?,
    ))
}

/// A split's maps and units: single images, or the sequences `job.seq` cuts.
pub(super) fn load_maps(
    job: &TrainJob,
    split: &str,
    cached: &mut dyn FnMut(Vec<PathBuf>, &str) -> Result<MapCache>,
) -> Result<SplitMaps> {
    let (db, q) = load_split(&job.dataset, split, job.skip_bad_names)?;
    let dist = job.opts.val_positive_dist;
    let paths = |r: &[crate::dataset::ImageRecord]| r.iter().map(|x| x.path.clone()).collect();
    match &job.seq {
        None => {
            let database = cached(paths(&db), &format!("{split} db"))?;
            let queries = cached(paths(&q), &format!("{split} queries"))?;
            Ok(SplitMaps::images(db, database, q, queries, dist))
        }
        Some(s) => {
            let db = s.cut(db, &format!("{split} database"))?;
            let q = s.cut(q, &format!("{split} query"))?;
            let database = cached(paths(&db.frames), &format!("{split} db frames"))?;
            let queries = cached(paths(&q.frames), &format!("{split} query frames"))?;
            sequences::split_maps(db, database, q, queries, dist)
        }
    }
}
