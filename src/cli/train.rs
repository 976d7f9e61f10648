//! `vgloc train`: train an aggregation head, and optionally the backbone's last layers (see
//! [`crate::train`]).

use anyhow::{ensure, Result};
use clap::Args;
use std::path::PathBuf;

use super::args::{AggregatorArgs, PreprocessArgs};
use crate::model::runtime::{RuntimeOptions, Threads};
use crate::sequence::layers::{NonLocalMode, SeqInit};
use crate::sequence::SeqAggregator;
use crate::train::finetune::TrainBackbone;
use crate::train::mining::{Mining, MiningOptions};
use crate::train::optim::OptimKind;
use crate::train::pairs::MultiSimilarity;
use crate::train::run::{default_images_per_place, LoopOptions, LossKind};
use crate::train::sequences::SeqTraining;
use crate::train::{default_lr, log_path, state_path, train, FcInit, TrainJob};

/// `vgloc train` arguments (DVGB's flag names, with dashes).
#[derive(Debug, Clone, Args)]
pub struct TrainArgs {
    /// ONNX backbone (its frozen part runs once per image and its feature maps are cached).
    #[arg(long)]
    pub model: PathBuf,
    /// Fine-tune the backbone with the head: `last-stage` trains what the benchmark trains
    /// (ResNet conv4_x on, VGG-16 conv5, EfficientNet-Lite's last kept stage) and writes
    /// HEAD.backbone.onnx (+ its sidecar) beside the head.
    #[arg(long, value_enum, default_value_t = TrainBackbone::None)]
    pub train_backbone: TrainBackbone,
    /// Fine-tune a model of your own from this ONNX node on (the first node to train; the
    /// error lists the model's last Conv nodes).
    #[arg(long, value_name = "NODE")]
    pub train_from: Option<String>,
    /// Augment the training steps as the benchmark does (thesis Figure 4.3), e.g.
    /// `contrast=2,hflip=0.5`: brightness, contrast, saturation, hue (ColorJitter), perspective
    /// (RandomPerspective's distortion, p 0.5), crop (RandomResizedCrop scale 1 − x … 1),
    /// rotation (degrees) on each query each time it is drawn, through the backbone; hflip
    /// flips a whole step (queries, positives, negatives) with that probability.
    #[arg(long, value_name = "SPEC")]
    pub augment: Option<crate::train::augment::Augment>,
    #[command(flatten)]
    pub preprocess: PreprocessArgs,
    #[command(flatten)]
    pub aggregator: AggregatorArgs,
    #[command(flatten)]
    pub runtime: super::runtime::RuntimeArgs,
    /// GeM only: append a fully connected layer to D dimensions (+ L2), as --fc_output_dim.
    #[arg(long, value_name = "D")]
    pub fc_dim: Option<usize>,
    /// How the FC layer starts: the identity (the untrained head ranks as GeM) or random.
    #[arg(long, value_enum, default_value_t = FcInit::Identity)]
    pub fc_init: FcInit,
    /// Dataset root with images/{train,val}/{database,queries}.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Output head file (for `vgloc index --head`); HEAD.log.jsonl and HEAD.state.json go next to it.
    #[arg(long, value_name = "HEAD")]
    pub out: PathBuf,
    /// Hard positives (best-positive candidates) within this many metres.
    #[arg(long, default_value_t = 10.0)]
    pub train_positives_dist: f64,
    /// Soft positives (never negatives) and validation positives within this many metres.
    #[arg(long, default_value_t = 25.0)]
    pub val_positive_dist: f64,
    /// Negative mining.
    #[arg(long, value_enum, default_value_t = Mining::Partial)]
    pub mining: Mining,
    /// Random database images negatives are searched in.
    #[arg(long, default_value_t = 1000)]
    pub neg_samples_num: usize,
    /// Negatives per query.
    #[arg(long, default_value_t = 10)]
    pub negs_num_per_query: usize,
    /// Queries mined per loop (descriptors refreshed under the current weights).
    #[arg(long, default_value_t = 1000)]
    pub cache_refresh_rate: usize,
    /// Queries per epoch (a multiple of --cache-refresh-rate).
    #[arg(long, default_value_t = 5000)]
    pub queries_per_epoch: usize,
    /// Triplets (query, positive, negatives) per optimiser step; with
    /// `--loss multi-similarity`, places (P of P × K).
    #[arg(long, default_value_t = 4)]
    pub train_batch_size: usize,
    /// Triplet loss margin.
    #[arg(long, default_value_t = 0.1)]
    pub margin: f32,
    /// The loss: DVGB's triplet loss over mined triplets, or the multi-similarity loss over
    /// batches of places (a query and its hard positives), mined inside each batch.
    #[arg(long, value_enum, default_value_t = LossKind::Triplet)]
    pub loss: LossKind,
    /// Images per place (K of P × K; the query and K − 1 hard positives) with
    /// `--loss multi-similarity`.
    #[arg(long, value_name = "K", default_value_t = default_images_per_place())]
    pub images_per_place: usize,
    /// Multi-similarity α (the positives' scale).
    #[arg(long, default_value_t = 1.0)]
    pub ms_alpha: f32,
    /// Multi-similarity β (the negatives' scale).
    #[arg(long, default_value_t = 50.0)]
    pub ms_beta: f32,
    /// Multi-similarity base λ (GSV-Cities' 0; the paper's 0.5).
    #[arg(long, default_value_t = 0.0)]
    pub ms_base: f32,
    /// The multi-similarity miner's ε (0 keeps every pair, no mining).
    #[arg(long, default_value_t = 0.1)]
    pub ms_epsilon: f32,
    /// Optimiser.
    #[arg(long, value_enum, default_value_t = OptimKind::Adam)]
    pub optim: OptimKind,
    /// Learning rate of the head [default: the head's, see `train::default_lr`: NetVLAD
    /// 1e-3, GeM (+FC) 1e-4]. DVGB's 1e-5 fine-tunes backbone and head together; a head
    /// alone on a frozen backbone needs more, and how much depends on the head (measured on
    /// the city's val split; BENCHMARKS.md).
    #[arg(long)]
    pub lr: Option<f32>,
    /// Learning rate of the fine-tuned backbone layers (--train-backbone, --train-from): DVGB's
    /// 1e-5, at which it fine-tunes backbone and head; the head keeps --lr.
    #[arg(long, default_value_t = crate::train::run::default_backbone_lr())]
    pub backbone_lr: f32,
    /// Most epochs.
    #[arg(long, default_value_t = 1000)]
    pub epochs_num: usize,
    /// Stop after this many epochs without a better validation Recall@5.
    #[arg(long, default_value_t = 3)]
    pub patience: usize,
    /// Continue the run whose HEAD.state.json is next to --out.
    #[arg(long)]
    pub resume: bool,
    /// Most memory the cached feature maps may use, in MB.
    #[arg(long, default_value_t = 4096)]
    pub cache_mb: usize,
    /// Skip files whose names are not @east@north@... geotags (with a warning).
    #[arg(long)]
    pub skip_bad_names: bool,
    /// Do not score the initial and best heads on the test split after training.
    #[arg(long)]
    pub no_test: bool,
    #[command(flatten)]
    pub seq: SeqTrainArgs,
}

/// Sequence training (thesis chapter 6): `--seq-len F` trains on query and database
/// sequences cut as `vgloc index --seq-len F` cuts them.
#[derive(Debug, Clone, Args, Default)]
pub struct SeqTrainArgs {
    #[command(flatten)]
    pub window: super::args::SeqWindowArgs,
    /// How a sequence's frames become one descriptor, trained with the head (with
    /// --seq-len) [default: seqvlad]; transformer's output is its CLS token.
    #[arg(long, value_parser = crate::names::subset::<SeqAggregator>(|a| a.trains()))]
    pub seq_aggregator: Option<SeqAggregator>,
    /// fc: output dimension [default: the frame descriptor's].
    #[arg(long, value_name = "D")]
    pub seq_fc_dim: Option<usize>,
    /// transformer: attention heads (must divide the frame descriptor's dimension).
    #[arg(long, default_value_t = 16)]
    pub seq_heads: usize,
    /// transformer: encoder blocks.
    #[arg(long, default_value_t = 6)]
    pub seq_blocks: usize,
    /// transformer: hidden units of each block's MLP [default: 4 × the frame descriptor's
    /// dimension].
    #[arg(long, value_name = "N")]
    pub seq_ff: Option<usize>,
    /// How fc and transformer start: as the mean of the frames (see README) or at PyTorch's
    /// random initialisation.
    #[arg(long, value_enum, default_value_t = SeqInit::Mean)]
    pub seq_init: SeqInit,
    /// seqvlad: non-local blocks on the frames' maps before it (thesis Table 6.5): 2d
    /// (within each frame), 2d+t (then across frames at each location) or 3d (over every
    /// location of every frame). They start as the identity.
    #[arg(long, value_name = "KIND", value_enum)]
    pub seq_nonlocal: Option<NonLocalMode>,
    /// Non-local bottleneck channels (the thesis's best: 32).
    #[arg(long, value_name = "C", default_value_t = 32)]
    pub seq_nl_channels: usize,
    /// Learning rate of the sequence layer (fc, transformer, non-local blocks) [default:
    /// --lr]. A large layer over a small head moves far at the head's rate.
    #[arg(long, value_name = "LR")]
    pub seq_lr: Option<f32>,
    /// Non-local residual weight (Table 6.5: 1 or 2).
    #[arg(long, value_name = "R", default_value_t = 1.0)]
    pub seq_nl_weight: f32,
}

impl SeqTrainArgs {
    /// The sequence training these flags ask for (none without --seq-len).
    pub fn training(&self) -> Result<Option<SeqTraining>> {
        let Some(len) = self.window.seq_len else {
            ensure!(
                !self.window.any_set()
                    && self.seq_aggregator.is_none()
                    && self.seq_fc_dim.is_none()
                    && self.seq_ff.is_none()
                    && self.seq_nonlocal.is_none()
                    && self.seq_lr.is_none(),
                "sequence flags (--seq-aggregator, --seq-order-field, ...) need --seq-len F"
            );
            return Ok(None);
        };
        Ok(Some(SeqTraining {
            window: self.window.window(len),
            aggregator: self.seq_aggregator.unwrap_or(SeqAggregator::Seqvlad),
            fc_dim: self.seq_fc_dim,
            heads: self.seq_heads,
            blocks: self.seq_blocks,
            ff: self.seq_ff,
            init: self.seq_init,
            nonlocal: self
                .seq_nonlocal
                .map(|k| (k, self.seq_nl_channels, self.seq_nl_weight)),
        }))
    }
}

/// The training job `a` describes (what `vgloc train` runs; the demo runs one too).
pub fn job(a: &TrainArgs) -> Result<TrainJob> {
    let head = a.aggregator.spec()?;
    let lr = a.lr.unwrap_or_else(|| default_lr(head.kind));
    ensure!(
        a.aggregator.pca.is_none(),
        "--pca is a closed-form step after training: pass it to `vgloc index --head HEAD --pca D`"
    );
    ensure!(a.fc_dim != Some(0), "--fc-dim must be at least 1");
    let card = a.preprocess.card_for(&a.model)?;
    Ok(TrainJob {
        model: a.model.clone(),
        card,
        // Feature maps are computed one image at a time: each run gets every core.
        runtime: RuntimeOptions {
            choice: a.runtime.given()?.unwrap_or_default(),
            threads: Threads::fixed(0),
        },
        dataset: a.dataset.clone(),
        head,
        fc_dim: a.fc_dim,
        fc_init: a.fc_init,
        hard_dist: a.train_positives_dist,
        opts: LoopOptions {
            mining: MiningOptions {
                method: a.mining,
                neg_samples_num: a.neg_samples_num,
                negs_num_per_query: a.negs_num_per_query,
                cache_refresh_rate: a.cache_refresh_rate,
            },
            train_batch_size: a.train_batch_size,
            margin: a.margin,
            optim: a.optim,
            lr,
            backbone_lr: a.backbone_lr,
            seq_lr: a.seq.seq_lr,
            epochs_num: a.epochs_num,
            patience: a.patience,
            queries_per_epoch: a.queries_per_epoch,
            val_positive_dist: a.val_positive_dist,
            seed: a.aggregator.seed,
            progress: true,
            loss: a.loss,
            ms: MultiSimilarity {
                alpha: a.ms_alpha,
                beta: a.ms_beta,
                base: a.ms_base,
                epsilon: (a.ms_epsilon > 0.0).then_some(a.ms_epsilon),
            },
            images_per_place: a.images_per_place,
        },
        cache_mb: a.cache_mb,
        train_backbone: a.train_backbone,
        augment: a.augment,
        seq: a.seq.training()?,
        train_from: a.train_from.clone(),
        out: a.out.clone(),
        resume: a.resume,
        skip_bad_names: a.skip_bad_names,
        test: !a.no_test,
    })
}

/// Runs `vgloc train`.
pub fn run(a: TrainArgs) -> Result<()> {
    let outcome = train(&job(&a)?)?;
    let s = &outcome.state;
    let best = s.history.iter().rfind(|l| l.best);
    outln!(
        "{}: {} epochs, validation R@1/R@5 {:.1}/{:.1} before, {} → {} (log {}, state {})",
        s.best_head.label(),
        s.epochs_done,
        s.initial.0,
        s.initial.1,
        best.map_or(
            "no epoch validated better: the initial weights are kept".into(),
            |l| format!("{:.1}/{:.1} best (epoch {})", l.val_r1, l.val_r5, l.epoch)
        ),
        a.out.display(),
        log_path(&a.out).display(),
        state_path(&a.out).display()
    )?;
    if let Some(t) = &outcome.test {
        outln!(
            "test split ({} queries): R@1/R@5 {:.1}/{:.1} initial, {:.1}/{:.1} trained",
            t.queries,
            t.initial.0,
            t.initial.1,
            t.best.0,
            t.best.1
        )?;
    }
    Ok(())
}
