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
mod initial;
pub mod mining;
pub mod net;
pub mod optim;
mod resume;
pub mod run;
pub mod sequences;
mod splits;
pub mod units;

use crate::model::runtime::RuntimeOptions;
use anyhow::{ensure, Context, Result};
use std::io::Write as _;
use std::path::{Path, PathBuf};

use crate::aggregate::{Aggregator, AggregatorKind, AggregatorSpec};
use crate::model::ModelCard;
use crate::query::load_backbone;
use crate::sequence::layers::SeqLayer;
use cache::MapCache;
use file::{HeadFile, HEAD_FORMAT};
pub use initial::initial_head;
use mining::MiningSet;
use net::Net;
use run::{LoopOptions, TrainState};
use splits::load_maps;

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

/// Runs a training job: caches, initial head (or the resume state), loop, head file.
pub fn train(job: &TrainJob) -> Result<TrainOutcome> {
    engine::available()?;
    if let Some(s) = &job.seq {
        s.check(job.head.kind == AggregatorKind::Netvlad)?;
        ensure!(
            job.augment.is_none(),
            "--augment is not available with --seq-len yet"
        );
    }
    let soft = job.opts.val_positive_dist;
    let split = match (job.train_backbone, &job.train_from) {
        (finetune::TrainBackbone::None, None) => None,
        (choice, from) => {
            let model = finetune::read_model(&job.model)?;
            match finetune::cut_node(&model, choice, from.as_deref())? {
                Some(node) => Some(finetune::prepare(model, &node)?),
                None => None,
            }
        }
    };
    let tail = split.as_ref().map(|s| &s.tail);
    let (backbone, sha) = match &split {
        Some(s) => {
            // The runtime caches the prefix's output, the tail's input.
            let prefix = finetune::write_prefix(s, &job.out)?;
            let card = ModelCard {
                channels: None,
                stride: None,
                ..job.card.clone()
            };
            let loaded = load_backbone(&prefix, card, &job.runtime);
            let _ = std::fs::remove_file(&prefix);
            (loaded?.0, crate::model::zoo::sha256_file(&job.model)?)
        }
        None => load_backbone(&job.model, job.card.clone(), &job.runtime)?,
    };
    let mut budget = job.cache_mb.saturating_mul(1_000_000);
    let mut cached = |paths: Vec<PathBuf>, label: &str| -> Result<MapCache> {
        let label = if job.opts.progress { label } else { "" };
        let c = cache::extract(backbone.as_ref(), &paths, label, budget)?;
        budget = budget.saturating_sub(c.bytes());
        Ok(c)
    };
    let train = load_maps(job, "train", &mut cached)?;
    let val = load_maps(job, "val", &mut cached)?;
    let set = match &job.seq {
        None => MiningSet::new(&train.db_records, &train.q_records, job.hard_dist, soft)?,
        Some(_) => sequences::mining_set(&train, job.hard_dist, soft)?,
    };
    tracing::info!(
        kept = set.len(),
        dropped = set.dropped,
        "training queries with a hard positive within {} m ({} dropped without one)",
        job.hard_dist,
        set.dropped
    );
    let cut_channels = train.database.channels();
    for c in [&train.queries, &val.database, &val.queries] {
        ensure!(
            c.channels() == cut_channels,
            "feature maps disagree on channels between splits: {} vs {cut_channels}",
            c.channels()
        );
    }
    let cache_bytes: usize = [&train.database, &train.queries, &val.database, &val.queries]
        .iter()
        .map(|c| c.bytes())
        .sum();
    tracing::info!(
        "feature-map cache: {} maps, {:.1} MB as f16 (budget --cache-mb {})",
        train.database.len() + train.queries.len() + val.database.len() + val.queries.len(),
        cache_bytes as f64 / 1e6,
        job.cache_mb
    );
    let state = if job.resume {
        resume::load(job, &sha, tail)?
    } else {
        let (head, first) = match tail {
            // The head starts on what the tail gives at its initial values.
            Some(t) => {
                let maps: Vec<_> = (0..train.database.len())
                    .map(|i| train.database.get(i))
                    .collect();
                let mut through = MapCache::default();
                for m in engine::run_tail(t, &t.initial(), &maps)? {
                    through.push(&m)?;
                }
                let head = initial_head(&job.head, job.fc_dim, job.fc_init, &through)?;
                (head, through.get(0))
            }
            None => (
                initial_head(&job.head, job.fc_dim, job.fc_init, &train.database)?,
                train.database.get(0),
            ),
        };
        let seq = match &job.seq {
            Some(s) => {
                let dim = sequences::frame_dim(&head, &first)?;
                let layer = s.initial_layer(dim, first.channels, job.opts.seed)?;
                Some((s.aggregator, s.window.len, layer))
            }
            None => None,
        };
        let _ = std::fs::remove_file(log_path(&job.out));
        TrainState::new(head, tail, seq, set.len(), &val, &job.opts)?
    };
    let channels = match tail {
        Some(t) => engine::run_tail(t, &t.initial(), &[train.database.get(0)])?[0].channels,
        None => cut_channels,
    };
    tracing::info!(
        head = %state.head.label(),
        "initial validation R@1 {:.1}, R@5 {:.1}",
        state.initial.0,
        state.initial.1
    );
    let state_seq = state.seq;
    // The head file names the backbone it describes: the fine-tuned one when there is one.
    let save_head =
        |agg: &Aggregator, values: Option<&[f32]>, layer: Option<&SeqLayer>| -> Result<()> {
            let (model_sha256, backbone) = match (&split, values) {
                (Some(s), Some(v)) => (
                    finetune::save(s, v, &job.card, &job.out)?,
                    Some(finetune::backbone_path(&job.out)),
                ),
                _ => (sha.clone(), None),
            };
            HeadFile {
                format: HEAD_FORMAT.into(),
                aggregator: agg.clone(),
                channels,
                model_sha256: Some(model_sha256),
                source: format!("vgloc train on {}", job.dataset.display()),
                backbone: backbone.and_then(|p| Some(p.file_name()?.to_string_lossy().to_string())),
                sequence: state_seq.map(|(aggregator, frames)| file::SeqHeadPart {
                    aggregator,
                    frames,
                    layer: layer.cloned(),
                }),
            }
            .save(&job.out)
        };
    let mut on_epoch = |s: &TrainState| -> Result<()> {
        let line = s.history.last().expect("an epoch was logged");
        tracing::info!(
            "epoch {}: loss {:.4} over {} triplets, val R@1 {:.1} R@5 {:.1}{} ({:.1} s{})",
            line.epoch,
            line.loss,
            line.triplets,
            line.val_r1,
            line.val_r5,
            if line.best { " (best)" } else { "" },
            line.seconds,
            match job.augment {
                Some(a) if a.changes_queries() => format!(
                    ", of which {:.1} s augmenting queries through the backbone",
                    line.augment_seconds
                ),
                _ => String::new(),
            }
        );
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(log_path(&job.out))
            .with_context(|| format!("opening {}", log_path(&job.out).display()))?;
        writeln!(log, "{}", serde_json::to_string(line)?)?;
        save_head(&s.best_head, s.best_tail.as_deref(), s.best_layer.as_ref())?;
        let tmp = state_path(&job.out).with_extension("tmp");
        std::fs::write(&tmp, serde_json::to_vec(&(&sha, s))?)?;
        std::fs::rename(&tmp, state_path(&job.out))?;
        Ok(())
    };
    let initial_head = match job.resume {
        true => None,
        false => Some((state.head.clone(), state.layer.clone())),
    };
    let augmented = match job.augment {
        Some(a) => Some(augmented_maps::Augmented::new(
            a,
            backbone.as_ref(),
            &train.db_records,
            &train.q_records,
            job.cache_mb
                .saturating_mul(1_000_000)
                .saturating_sub(cache_bytes),
        )?),
        None => None,
    };
    let state = run::train(
        tail,
        &train,
        &set,
        &val,
        &job.opts,
        state,
        augmented.as_ref(),
        &mut on_epoch,
    )?;
    drop(augmented);
    save_head(
        &state.best_head,
        state.best_tail.as_deref(),
        state.best_layer.as_ref(),
    )?;
    drop((train, val));
    let test = match (
        job.test && job.dataset.join("images/test").is_dir(),
        initial_head,
    ) {
        (true, Some((initial, initial_layer))) => {
            let test = load_maps(job, "test", &mut cached)?;
            let start = tail.map(backbone_cut::Tail::initial);
            let initial_net = Net {
                head: &initial,
                tail: tail.zip(start.as_deref()),
                seq: state.seq.map(|(kind, frames)| net::SeqNet {
                    kind,
                    frames,
                    layer: initial_layer.as_ref(),
                }),
            };
            let scores = TestScores {
                initial: run::recalls(initial_net, &test)?,
                best: run::recalls(Net::of(&state, tail, true), &test)?,
                queries: test.q_units.len(),
            };
            let mut log = std::fs::OpenOptions::new()
                .append(true)
                .create(true)
                .open(log_path(&job.out))?;
            writeln!(log, "{}", serde_json::json!({ "test": &scores }))?;
            Some(scores)
        }
        _ => None,
    };
    Ok(TrainOutcome {
        state,
        dropped: set.dropped,
        cache_bytes,
        test,
    })
}
