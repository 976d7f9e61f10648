//! `vgloc train`: aggregation heads (NetVLAD, GeM with a trainable p and an optional FC,
//! CRN, RRM), sequence layers (SeqVLAD, FC, the Transformer encoder, non-local blocks) and,
//! with `--train-backbone`, the backbone's last stages, trained with the triplet loss as
//! DVGB's `train.py` does, with optional augmentation.
//!
//! The frozen part of the backbone runs once per image ([`cache`]; [`backbone_cut`] splits
//! the ONNX model where the trainable tail starts, [`augmented_maps`] the maps of augmented
//! queries); [`mining`] picks triplets with descriptors under the current weights, the
//! autodiff [`engine`] gives the loss's gradient in the net's parameter layout
//! ([`crate::trainable::Layout`]; each layer's graph lives beside its service forward),
//! [`optim`] steps, [`run`] is the loop with validation and early stopping, [`file`] the head file
//! `index --head` reads.

pub mod augment;
pub mod augmented_maps;
pub mod backbone_cut;
pub mod cache;
#[cfg(not(feature = "train"))]
#[path = "engine/absent.rs"]
pub mod engine;
#[cfg(feature = "train")]
pub mod engine;
pub mod file;
pub mod finetune;
pub mod import;
pub mod import_dinov2;
pub mod import_heads;
pub mod import_method;
pub mod import_mixvpr;
mod initial;
mod job;
pub mod mining;
pub mod net;
pub mod objective;
pub mod optim;
pub mod pairs;
pub mod places;
mod resume;
pub mod run;
pub mod sequences;
mod splits;
mod steps;
pub mod units;

use crate::model::runtime::RuntimeOptions;
use std::path::{Path, PathBuf};

use crate::aggregate::{AggregatorKind, AggregatorSpec};
use crate::model::ModelCard;
pub use initial::initial_head;
pub use job::train;
use run::{LoopOptions, TrainState};

/// The learning rate a head trains with unless `--lr` says otherwise. Chosen on the synthetic
/// city's val split (BENCHMARKS.md, "Training"): NetVLAD's val R@1 after 150 Adam steps was
/// 71.0 at 1e-3 vs 53.5 at 1e-4; GeM + FC's best val R@1/R@5 22.0/49.0 at 1e-4 vs 21.5/41.5 at
/// 1e-3, where the larger rate overfits the FC layer to the training district.
pub fn default_lr(kind: AggregatorKind) -> f32 {
    match kind {
        AggregatorKind::Netvlad | AggregatorKind::Crn => 1e-3,
        _ => 1e-4,
    }
}

/// How GeM's FC layer starts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum FcInit {
    /// The identity (padded with zeros): the untrained head ranks as GeM does. On a frozen
    /// backbone a random projection throws away what the features hold (city test R@1 11.5
    /// from a random FC vs 13.5 for GeM; BENCHMARKS.md).
    #[default]
    Identity,
    /// PyTorch's default `nn.Linear` initialisation, as DVGB (which also fine-tunes the backbone).
    Random,
}

/// A training run.
#[derive(Debug, Clone)]
pub struct TrainJob {
    /// ONNX backbone (frozen).
    pub model: PathBuf,
    /// Its preprocessing.
    pub card: ModelCard,
    /// The runtime that computes the feature maps.
    pub runtime: RuntimeOptions,
    /// Dataset root with `images/{train,val}/{database,queries}`.
    pub dataset: PathBuf,
    /// The head to start from (NetVLAD: k-means on training database maps; GeM).
    pub head: AggregatorSpec,
    /// GeM's FC output dimension.
    pub fc_dim: Option<usize>,
    /// GeM's FC initialisation.
    pub fc_init: FcInit,
    /// Hard positives radius (10 m).
    pub hard_dist: f64,
    /// The loop.
    pub opts: LoopOptions,
    /// Feature-map cache budget in MB.
    pub cache_mb: usize,
    /// Which part of the backbone trains with the head.
    pub train_backbone: finetune::TrainBackbone,
    /// Data augmentation of the training steps (`--augment`).
    pub augment: Option<augment::Augment>,
    /// Train on sequences of F frames (`--seq-len F`) instead of single images.
    pub seq: Option<sequences::SeqTraining>,
    /// The node a user's model is cut at (the first to train); overrides `train_backbone`.
    pub train_from: Option<String>,
    /// Output head file; the log and resume state go next to it.
    pub out: PathBuf,
    /// Continue from the resume state next to `out`.
    pub resume: bool,
    /// Skip files whose names are not geotags.
    pub skip_bad_names: bool,
    /// After training, score the initial and the best head on the test split (if present),
    /// as DVGB's `train.py` ends.
    pub test: bool,
}

/// What a run produced.
pub struct TrainOutcome {
    /// The final state (best head, history).
    pub state: TrainState,
    /// Training queries dropped for having no hard positive.
    pub dropped: usize,
    /// Bytes of the feature-map cache.
    pub cache_bytes: usize,
    /// Test split R@1/R@5 of the initial and the best head, when scored.
    pub test: Option<TestScores>,
}

/// Test split recalls, written as the last line of the log.
#[derive(Debug, Clone, serde::Serialize)]
pub struct TestScores {
    /// R@1, R@5 (%) of the head training started from.
    pub initial: (f64, f64),
    /// R@1, R@5 (%) of the best head.
    pub best: (f64, f64),
    /// Test queries.
    pub queries: usize,
}

/// `HEAD.log.jsonl`: one JSON line per epoch.
pub fn log_path(out: &Path) -> PathBuf {
    sibling(out, "log.jsonl")
}

/// `HEAD.state.json`: what `--resume` continues from.
pub fn state_path(out: &Path) -> PathBuf {
    sibling(out, "state.json")
}

fn sibling(out: &Path, ext: &str) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(format!(".{ext}"));
    out.with_file_name(name)
}
