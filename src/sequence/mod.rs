//! Sequence-based geo-localization (thesis Part II, chapters 5–6): match short sequences
//! of consecutive frames instead of single images.
//!
//! - [`windows`]: frames ordered into routes (file names, a name field or a CSV list; a
//!   group field or folder per route; optional gap splitting) and cut into odd, centred
//!   windows of F frames every S frames.
//! - [`vprbench`]: the VPR-Bench layout (`query/`, `ref/`, `ground_truth_new.npy`).
//! - [`descriptors`]: `seqvlad`, `cat` and `mean` sequence descriptors; building a
//!   sequence database.
//! - [`eval`]: seq2seq / im2seq / seq2im positives (thesis §5.1: a database sequence is
//!   positive when any of its frames is within the threshold of any query frame) and
//!   Recall@N, with the query frames in normal, reversed or shuffled order.
//!
//! A sequence database is an ordinary [`Database`] (any index type) whose row `i` is
//! sequence `i`, recorded by its centre frame, plus a sidecar `DB.seq.json` ([`SeqMeta`])
//! holding every frame and the frames of each row.

pub mod clip;
pub mod descriptors;
pub mod eval;
pub mod layers;
pub mod order;
pub mod vprbench;
pub mod windows;

pub use descriptors::{build_sequence_database, describe_sequence, sequence_descriptor};
pub use eval::{evaluate_sequences, EvalMode, Reorder, SeqEvalOptions, SeqEvaluation, Truth};
pub use windows::{build_sequences, FrameOrder, Sequences, WindowOptions};

use crate::dataset::ImageRecord;
use crate::index::{Database, SearchParams};
use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

named_enum! {
    /// How the frames of a sequence become one descriptor. (The variants' docs are the
    /// `--help` of `--seq-aggregator`: plain text, no links.)
    SeqAggregator("sequence aggregator") {
        /// NetVLAD over the local features of all frames together (order-free, K·C dims).
        Seqvlad = "seqvlad",
        /// Concatenated per-frame descriptors (order-sensitive, F·D dims).
        Cat = "cat",
        /// Mean of the per-frame descriptors (order-free, D dims).
        Mean = "mean",
        /// CAT followed by a trained fully connected layer (`SeqLayer::Fc`).
        Fc = "fc",
        /// A trained Transformer encoder over the frame descriptors (`SeqLayer::Transformer`).
        Transformer = "transformer",
        /// The descriptor a whole-clip model (TimeSformer) gives for the clip of exactly its
        /// F frames (`sequence::clip`).
        Clip = "clip",
    }
}

impl SeqAggregator {
    /// Whether its descriptors are laid out per frame position, so that a query sequence
    /// must have exactly the database's F frames (`seqvlad` and `mean` take any number).
    pub fn fixed_frames(self) -> bool {
        matches!(self, Self::Cat | Self::Fc | Self::Transformer | Self::Clip)
    }

    /// Whether it needs a trained [`layers::SeqLayer`] (from `vgloc train --seq-len F`).
    pub fn needs_layer(self) -> bool {
        matches!(self, Self::Fc | Self::Transformer)
    }

    /// Whether `vgloc train --seq-len F` trains a head with it: all but `clip`, whose
    /// descriptor is the whole-clip model's own.
    pub fn trains(self) -> bool {
        self != Self::Clip
    }
}

/// What a sequence database keeps besides the [`Database`]: the frames of each row.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeqMeta {
    /// How sequence descriptors were made from the pipeline's per-frame outputs.
    pub aggregator: SeqAggregator,
    /// How the database frames were cut into sequences.
    pub window: WindowOptions,
    /// Every database frame, route by route.
    pub frames: Vec<ImageRecord>,
    /// For each database row, its frames (indices into `frames`, in frame order).
    pub sequences: Vec<Vec<usize>>,
    /// The trained layer of `fc` and `transformer`, or `seqvlad`'s non-local blocks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layer: Option<layers::SeqLayer>,
    /// The order the database frames were described in when not their own (`index
    /// --seq-db-order`, Table 6.11's experiment).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub db_order: Option<eval::Reorder>,
}

/// A sequence database: the descriptor database and its [`SeqMeta`].
#[derive(Debug, Clone)]
pub struct SeqDatabase {
    /// Rows are sequences; `db.meta.records[i]` is the centre frame of sequence `i`.
    pub db: Database,
    /// The frames of each row.
    pub seq: SeqMeta,
}

/// The sidecar path of database `db`: `db` with `.seq.json` appended.
pub fn sidecar_path(db: &Path) -> PathBuf {
    let mut s = db.as_os_str().to_owned();
    s.push(".seq.json");
    PathBuf::from(s)
}

/// Reads the sidecar of `db_path` if there is one, checking it against the database.
pub fn load_sidecar(db_path: &Path, db: &Database) -> Result<Option<SeqMeta>> {
    let path = sidecar_path(db_path);
    if !path.is_file() {
        return Ok(None);
    }
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let seq: SeqMeta =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    check_meta(&seq, db)
        .with_context(|| format!("{} does not fit its database", path.display()))?;
    Ok(Some(seq))
}

fn check_meta(seq: &SeqMeta, db: &Database) -> Result<()> {
    match (&seq.layer, seq.aggregator.needs_layer()) {
        (Some(l), _) => l.fits(seq.aggregator, seq.window.len, "the sequences")?,
        (None, true) => bail!("{} sequences need their trained layer", seq.aggregator),
        (None, false) => {}
    }
    ensure!(
        seq.sequences.len() == db.len(),
        "{} sequences for {} database rows",
        seq.sequences.len(),
        db.len()
    );
    for (i, w) in seq.sequences.iter().enumerate() {
        ensure!(!w.is_empty(), "sequence {i} has no frames");
        ensure!(
            w.iter().all(|&f| f < seq.frames.len()),
            "sequence {i} names a frame past the {} frames",
            seq.frames.len()
        );
        ensure!(
            seq.frames[w[w.len() / 2]].path == db.meta.records[i].path,
            "row {i}: centre frame {} but the database records {}",
            seq.frames[w[w.len() / 2]].path.display(),
            db.meta.records[i].path.display()
        );
    }
    Ok(())
}

impl SeqDatabase {
    /// Writes the database and its sidecar `PATH.seq.json`.
    pub fn save(&self, path: &Path) -> Result<()> {
        self.db.save(path)?;
        let side = sidecar_path(path);
        crate::index::atomic::write_atomically(&side, |w| {
            Ok(std::io::Write::write_all(
                w,
                &serde_json::to_vec(&self.seq)?,
            )?)
        })
    }

    /// Reads a database written by [`SeqDatabase::save`]; fails if it has no sidecar.
    pub fn load(path: &Path) -> Result<SeqDatabase> {
        let db = Database::load(path)?;
        match load_sidecar(path, &db)? {
            Some(seq) => Ok(SeqDatabase { db, seq }),
            None => bail!(
                "{} is a single-image database (no {}); build it with `vgloc index --seq-len F`",
                path.display(),
                sidecar_path(path).display()
            ),
        }
    }

    /// The frames of row `i`, in order.
    pub fn frames_of(&self, i: usize) -> Vec<&ImageRecord> {
        self.seq.sequences[i]
            .iter()
            .map(|&f| &self.seq.frames[f])
            .collect()
    }

    /// Ranks the database sequences for a sequence descriptor (from
    /// [`describe_sequence`] with `self.seq.aggregator`).
    pub fn rank(
        &self,
        descriptor: &[f32],
        k: usize,
        params: &SearchParams,
    ) -> Result<Vec<RankedSequence<'_>>> {
        ensure!(
            descriptor.len() == self.db.meta.dim,
            "sequence descriptor has {} dimensions, the database {}",
            descriptor.len(),
            self.db.meta.dim
        );
        let hits = self.db.search_with(descriptor, k, params)?;
        Ok(hits
            .into_iter()
            .next()
            .unwrap_or_default()
            .into_iter()
            .map(|n| RankedSequence {
                row: n.index,
                score: n.score,
                centre: &self.db.meta.records[n.index],
                frames: self.frames_of(n.index),
            })
            .collect())
    }
}

/// One retrieved database sequence.
#[derive(Debug, Clone)]
pub struct RankedSequence<'a> {
    /// Database row.
    pub row: usize,
    /// Similarity score as the index reports it.
    pub score: f32,
    /// The centre frame: its position is the candidate position.
    pub centre: &'a ImageRecord,
    /// All frames of the sequence, in order.
    pub frames: Vec<&'a ImageRecord>,
}
