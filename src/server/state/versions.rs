//! Versions of an in-RAM database under online adds, left-right: searches and snapshots load
//! the current version and never wait; an add applies to the other copy (first the add that
//! copy missed, then its own) and swaps it in. An add thus costs its insertion twice, not a
//! copy of the database, and memory is two copies once a first add has happened. (A copy per
//! add, the first design, cost O(database) per add and, measured by the soak test, grew the
//! server's RSS from 47 to 591 MiB over 48,453 adds through the allocator's fragmentation.)

use crate::dataset::ImageRecord;
use crate::index::DescriptorStore;
use anyhow::{Context, Result};
use arc_swap::ArcSwap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// One version of the database.
pub type Version = Arc<Box<dyn DescriptorStore>>;

/// The loaded database: its current version, read without any lock, and what its online
/// updates share (the standby copy of adds, the snapshot lock).
pub struct Database {
    /// Descriptors and image metadata, in RAM or in an engine, copy-on-write: searches
    /// and snapshots load the current version without any lock; `POST /v1/images` adds to
    /// a copy of an in-RAM database and swaps it in (an engine adds in place), so a reader
    /// never waits on a writer.
    pub db: ArcSwap<Box<dyn DescriptorStore>>,
    /// The copy adds write to, one at a time (in RAM; see [`Standby`]).
    pub(super) standby: Mutex<Standby>,
    /// The file the database was loaded from (or its `milvus://` URL).
    pub db_path: PathBuf,
    /// Taken by snapshots, one at a time (they share a temporary file name).
    pub(super) snapshot_lock: Mutex<()>,
}

impl Database {
    /// `db`, loaded from `path`, as the first version.
    pub fn new(db: Box<dyn DescriptorStore>, path: &Path) -> Self {
        Database {
            db: ArcSwap::from_pointee(db),
            standby: Mutex::default(),
            db_path: path.to_path_buf(),
            snapshot_lock: Mutex::new(()),
        }
    }

    /// The current version of the database (never waits: an add in progress works on
    /// its own copy, and a version stays valid for as long as a reader holds it).
    pub fn db(&self) -> Arc<Box<dyn DescriptorStore>> {
        self.db.load_full()
    }
}

/// How long an add waits for the last readers of the other copy (searches hold it for
/// milliseconds) before it makes a fresh copy instead (a snapshot may hold it for minutes).
const READERS_GRACE: Duration = Duration::from_millis(20);

/// The copy that is not current, owned by the adds (one at a time, under a lock).
#[derive(Default)]
pub struct Standby {
    copy: Option<Version>,
    /// The add `copy` has not had: it was the current version when that add was made.
    missed: Option<(Vec<ImageRecord>, Vec<f32>)>,
}

impl Standby {
    /// Adds `records` to the in-RAM database `current` holds and makes the result current;
    /// returns the new ids and the new version. Nothing changes when an error is returned.
    pub fn add(
        &mut self,
        current: &ArcSwap<Box<dyn DescriptorStore>>,
        records: Vec<ImageRecord>,
        descriptors: &[f32],
    ) -> Result<(Vec<u64>, Version)> {
        let mut next = match self.copy.take().and_then(alone) {
            Some(mut copy) => {
                if let Some((r, d)) = self.missed.take() {
                    exclusive(&mut copy)
                        .add(r, &d)
                        .context("replaying the previous add on the standby copy")?;
                }
                copy
            }
            None => {
                self.missed = None;
                let ram = current.load_full();
                let ram = ram
                    .as_in_ram()
                    .context("only an in-RAM database has versions")?;
                Arc::new(Box::new(ram.clone()) as Box<dyn DescriptorStore>)
            }
        };
        let ids = match exclusive(&mut next).add(records.clone(), descriptors) {
            Ok(ids) => ids,
            Err(e) => {
                // `next` equals the current version again: keep it as the standby.
                self.copy = Some(next);
                return Err(e);
            }
        };
        self.copy = Some(current.swap(next.clone()));
        self.missed = Some((records, descriptors.to_vec()));
        Ok((ids, next))
    }
}

/// `copy` once no reader holds it any more, or `None` after [`READERS_GRACE`] (the readers
/// keep it alive until they are done; the caller makes a fresh copy).
fn alone(mut copy: Version) -> Option<Version> {
    let t = Instant::now();
    loop {
        // arc-swap turns every reader of a version it swapped out into a counted
        // reference, so the count is the number of readers.
        if Arc::get_mut(&mut copy).is_some() {
            return Some(copy);
        }
        if t.elapsed() > READERS_GRACE {
            return None;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn exclusive(v: &mut Version) -> &mut Box<dyn DescriptorStore> {
    Arc::get_mut(v).expect("a standby copy no reader holds")
}
