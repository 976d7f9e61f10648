//! The training loop of DVGB's `train.py` on cached feature maps: per epoch
//! `queries_per_epoch / cache_refresh_rate` mining loops, batches of triplets, the triplet
//! loss over the batch's (query, positive, negative) triplets divided by their number, an
//! optimiser step; validation Recall@1/5 after each epoch, early stop on R@5. With
//! `--loss multi-similarity` a loop's queries become batches of places instead
//! ([`super::places`]) and each step minimises the multi-similarity loss over their pairs.

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};
use std::time::Instant;

use super::augmented_maps::Augmented;
use super::backbone_cut::Tail;
use super::mining::{MiningOptions, MiningSet};
use super::net::{Net, SeqNet};
use super::optim::{OptimKind, Optimizer};
use super::pairs::MultiSimilarity;
use super::steps::{place_loop, triplet_loop, LoopCtx, Totals};
pub use super::units::{describe, recalls, SplitMaps};
use crate::aggregate::Aggregator;
use crate::rng::Rng;
use crate::sequence::layers::SeqLayer;
use crate::sequence::SeqAggregator;

/// Loop settings (DVGB's names).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LoopOptions {
    /// Mining.
    pub mining: MiningOptions,
    /// Triplets per optimiser step (4).
    pub train_batch_size: usize,
    /// Triplet margin (0.1).
    pub margin: f32,
    /// Optimiser (Adam).
    pub optim: OptimKind,
    /// Learning rate (of the head).
    pub lr: f32,
    /// Learning rate of a fine-tuned backbone tail (DVGB's 1e-5).
    #[serde(default = "default_backbone_lr")]
    pub backbone_lr: f32,
    /// Learning rate of the sequence layer (`fc`, `transformer`, non-local blocks) when not
    /// the head's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub seq_lr: Option<f32>,
    /// Most epochs.
    pub epochs_num: usize,
    /// Epochs without a better validation R@5 before stopping (3).
    pub patience: usize,
    /// Queries per epoch (5000, a multiple of the cache refresh rate).
    pub queries_per_epoch: usize,
    /// Validation positives radius in metres (25).
    pub val_positive_dist: f64,
    /// Seed of every random choice.
    pub seed: u64,
    /// Show progress bars.
    pub progress: bool,
    /// The loss (triplet, DVGB's).
    #[serde(default)]
    pub loss: LossKind,
    /// The multi-similarity loss's and miner's settings.
    #[serde(default)]
    pub ms: MultiSimilarity,
    /// Images per place in a multi-similarity batch (K; 4 as GSV-Cities).
    #[serde(default = "default_images_per_place")]
    pub images_per_place: usize,
}

named_enum! {
    /// What training minimises.
    #[derive(Default)]
    LossKind("loss") {
        /// The triplet margin loss over mined (query, positive, negative) triplets (DVGB's).
        #[default]
        Triplet = "triplet",
        /// The multi-similarity loss over batches of P places × K images, its miner inside
        /// each batch (GSV-Cities, MixVPR, BoQ, SALAD).
        MultiSimilarity = "multi-similarity",
    }
}

/// GSV-Cities' images per place.
pub fn default_images_per_place() -> usize {
    4
}

/// Mixed into the seed for the augmentation's random stream.
const AUGMENT_STREAM: u64 = 0xA06_3E17;

/// DVGB's learning rate, which it fine-tunes the backbone (and head) with.
pub fn default_backbone_lr() -> f32 {
    1e-5
}

/// One epoch's line of the log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    /// 1-based epoch.
    pub epoch: usize,
    /// Mean loss per triplet over the epoch's steps.
    pub loss: f64,
    /// Triplets trained on (query, positive, negative).
    pub triplets: usize,
    /// Pairs the multi-similarity miner kept over the epoch (positive + negative).
    #[serde(default)]
    pub pairs: usize,
    /// Validation Recall@1 (%).
    pub val_r1: f64,
    /// Validation Recall@5 (%).
    pub val_r5: f64,
    /// Seconds the epoch took (mining, training, validation).
    pub seconds: f64,
    /// Of which augmenting queries took (decode, transform, backbone; `--augment`).
    #[serde(default)]
    pub augment_seconds: f64,
    /// Whether this epoch's weights are the best so far.
    pub best: bool,
}

/// Everything needed to continue a run (`--resume`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState {
    /// Epochs done.
    pub epochs_done: usize,
    /// Current weights.
    pub head: Aggregator,
    /// Best weights so far (by validation R@5).
    pub best_head: Aggregator,
    /// Best validation R@5 (%) so far; starts at the initial weights' (DVGB starts at 0, so
    /// its first epoch is kept even when it made the head worse).
    pub best_r5: f64,
    /// Validation R@1 (%) of the best weights: breaks R@5 ties (a small validation set
    /// saturates R@5).
    #[serde(default)]
    pub best_r1: f64,
    /// Epochs since the best.
    pub not_improved: usize,
    /// Optimiser moments.
    pub optimizer: Optimizer,
    /// Previous negatives per kept query (`full` mining).
    pub neg_cache: Vec<Vec<usize>>,
    /// Validation R@1, R@5 of the initial weights.
    pub initial: (f64, f64),
    /// Epoch lines so far.
    pub history: Vec<EpochLog>,
    /// Stopped early (patience exhausted); a run that reached --epochs-num can resume with more.
    pub finished: bool,
    /// The backbone tail's current values, when it is fine-tuned.
    #[serde(default)]
    pub tail: Option<Vec<f32>>,
    /// The tail's values at the best epoch.
    #[serde(default)]
    pub best_tail: Option<Vec<f32>>,
    /// The sequence aggregator and F, when units are sequences.
    #[serde(default)]
    pub seq: Option<(SeqAggregator, usize)>,
    /// The sequence layer's current weights (`fc`, `transformer`).
    #[serde(default)]
    pub layer: Option<SeqLayer>,
    /// The sequence layer at the best epoch.
    #[serde(default)]
    pub best_layer: Option<SeqLayer>,
}

impl<'a> Net<'a> {
    /// The current weights of `state` (`best`: the best ones) over `tail`.
    pub fn of(state: &'a TrainState, tail: Option<&'a Tail>, best: bool) -> Self {
        let (head, values, layer) = match best {
            true => (
                &state.best_head,
                state.best_tail.as_deref(),
                state.best_layer.as_ref(),
            ),
            false => (&state.head, state.tail.as_deref(), state.layer.as_ref()),
        };
        Net {
            head,
            tail: tail.zip(values),
            seq: state.seq.map(|(kind, frames)| SeqNet {
                kind,
                frames,
                layer,
            }),
        }
    }
}

impl TrainState {
    /// A fresh run from `head` (after `tail` at its initial values, when fine-tuning; over
    /// `seq`'s aggregator, F and layer when units are sequences), evaluated on `val` for the
    /// initial recalls.
    pub fn new(
        head: Aggregator,
        tail: Option<&Tail>,
        seq: Option<(SeqAggregator, usize, Option<SeqLayer>)>,
        queries: usize,
        val: &SplitMaps,
        opts: &LoopOptions,
    ) -> Result<Self> {
        head.check_trainable()?;
        let values = tail.map(Tail::initial);
        let (seq, layer) = match seq {
            Some((kind, f, layer)) => (Some((kind, f)), layer),
            None => (None, None),
        };
        let net = Net {
            head: &head,
            tail: tail.zip(values.as_deref()),
            seq: seq.map(|(kind, frames)| SeqNet {
                kind,
                frames,
                layer: layer.as_ref(),
            }),
        };
        let initial = recalls(net, val)?;
        let optimizer = Optimizer::new(opts.optim, opts.lr, net.layout())
            .with_group_lr("seq", opts.seq_lr.unwrap_or(opts.lr))
            .with_group_lr("tail", opts.backbone_lr);
        Ok(TrainState {
            epochs_done: 0,
            best_head: head.clone(),
            head,
            best_r5: initial.1,
            best_r1: initial.0,
            not_improved: 0,
            optimizer,
            neg_cache: vec![Vec::new(); queries],
            initial,
            history: Vec::new(),
            finished: false,
            best_tail: values.clone(),
            tail: values,
            seq,
            best_layer: layer.clone(),
            layer,
        })
    }
}

impl LoopOptions {
    /// Refuses options the loop cannot run (checked before any map is cached).
    pub fn check(&self) -> Result<()> {
        let rate = self.mining.cache_refresh_rate;
        ensure!(
            self.train_batch_size >= 1,
            "--train-batch-size must be at least 1"
        );
        ensure!(
            rate >= 1
                && self.queries_per_epoch >= rate
                && self.queries_per_epoch.is_multiple_of(rate),
            "--queries-per-epoch ({}) must be a multiple of --cache-refresh-rate ({rate})",
            self.queries_per_epoch
        );
        ensure!(
            self.loss == LossKind::Triplet || self.images_per_place >= 2,
            "--images-per-place must be at least 2 (a place needs a positive pair)"
        );
        for (flag, lr) in [
            ("--lr", self.lr),
            ("--backbone-lr", self.backbone_lr),
            ("--seq-lr", self.seq_lr.unwrap_or(self.lr)),
        ] {
            ensure!(
                lr.is_finite() && lr > 0.0,
                "{flag} must be finite and > 0, got {lr}"
            );
        }
        Ok(())
    }
}

/// Refuses options the loop cannot run and a state that is not this job's.
fn check_options(
    tail: Option<&Tail>,
    set: &MiningSet,
    opts: &LoopOptions,
    state: &TrainState,
) -> Result<()> {
    opts.check()?;
    ensure!(
        state.neg_cache.len() == set.len(),
        "the resume file has {} training queries, the dataset {}: not the same dataset",
        state.neg_cache.len(),
        set.len()
    );
    ensure!(
        tail.map(Tail::len) == state.tail.as_ref().map(Vec::len),
        "the resume file's backbone tail does not match --train-backbone / --train-from"
    );
    Ok(())
}

/// Trains from `state` (over `tail`, when fine-tuning) until `epochs_num` or early stop;
/// `on_epoch` sees the state after each epoch (to write the log and the resume file).
#[allow(clippy::too_many_arguments)]
pub fn train(
    tail: Option<&Tail>,
    train: &SplitMaps,
    set: &MiningSet,
    val: &SplitMaps,
    opts: &LoopOptions,
    mut state: TrainState,
    augmented: Option<&Augmented>,
    on_epoch: &mut dyn FnMut(&TrainState) -> Result<()>,
) -> Result<TrainState> {
    check_options(tail, set, opts, &state)?;
    let rate = opts.mining.cache_refresh_rate;
    let loops = opts.queries_per_epoch / rate;
    while state.epochs_done < opts.epochs_num && !state.finished {
        let started = Instant::now();
        let epoch = state.epochs_done + 1;
        let mut rng = Rng::derive(opts.seed, epoch as u64);
        // Its own stream: a run without --augment draws exactly what it drew before.
        let mut aug = augmented.map(|a| {
            (
                a,
                Rng::derive(opts.seed ^ AUGMENT_STREAM, epoch as u64),
                0.0,
            )
        });
        let mut totals = Totals::default();
        for l in 0..loops {
            let label = format!("epoch {epoch} loop {}/{loops}", l + 1);
            let ctx = LoopCtx {
                tail,
                train,
                set,
                opts,
                label: &label,
                epoch,
            };
            match opts.loss {
                LossKind::Triplet => {
                    triplet_loop(&mut state, &ctx, &mut rng, aug.as_mut(), &mut totals)?
                }
                LossKind::MultiSimilarity => {
                    place_loop(&mut state, &ctx, &mut rng, aug.as_mut(), &mut totals)?
                }
            }
        }
        let (val_r1, val_r5) = recalls(Net::of(&state, tail, false), val)?;
        let best = val_r5 > state.best_r5 || (val_r5 == state.best_r5 && val_r1 > state.best_r1);
        if best {
            state.best_r5 = val_r5;
            state.best_r1 = val_r1;
            state.best_head = state.head.clone();
            state.best_tail = state.tail.clone();
            state.best_layer = state.layer.clone();
            state.not_improved = 0;
        } else {
            state.not_improved += 1;
        }
        state.epochs_done = epoch;
        state.finished = state.not_improved >= opts.patience;
        state.history.push(EpochLog {
            epoch,
            loss: totals.loss / totals.steps.max(1) as f64,
            triplets: totals.triplets,
            pairs: totals.pairs,
            val_r1,
            val_r5,
            seconds: started.elapsed().as_secs_f64(),
            augment_seconds: aug.map_or(0.0, |(_, _, s)| s),
            best,
        });
        on_epoch(&state)?;
    }
    Ok(state)
}
