//! `vgloc bench train`: the training engine's cost on a real model's cut — optimiser steps
//! (forward, backward, Adam over the tail, the head and a sequence layer) and forward-only
//! descriptors (what mining and validation run) — on random maps of the cut's shape, for a
//! side-by-side with PyTorch (`bench/train_speed.py`, `bench/train-speed.sh`). With
//! `--seq-len F` a unit is F maps (thesis Tables 6.7 / 6.8's training memory per triplet:
//! the steps' peak resident memory above what the process held before them).

use anyhow::{ensure, Result};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

use crate::aggregate::{Aggregator, AggregatorSpec};
use crate::bench::stream::{peak_rss_bytes, reset_peak_rss, rss_bytes};
use crate::model::runtime::{BackboneOutput, RuntimeOptions, Threads};
use crate::model::FeatureMap;
use crate::model::ModelCard;
use crate::rng::Rng;
use crate::sequence::layers::SeqLayer;
use crate::train::backbone_cut::Tail;
use crate::train::engine::{self, TripletSlots};
use crate::train::finetune::{self, TrainBackbone};
use crate::train::net::{Net, NetMut, SeqNet};
use crate::train::optim::{OptimKind, Optimizer};
use crate::train::sequences::SeqTraining;
use crate::trainable::Layer;

/// `vgloc bench train`'s own arguments; the flags it shares with `vgloc train` (the
/// preprocessing, the aggregator, the sequence units) are the CLI's, passed in resolved as
/// [`Shared`].
#[derive(Debug, Clone, Args)]
pub struct BenchTrainArgs {
    /// ONNX backbone.
    #[arg(long)]
    pub model: PathBuf,
    /// Where the trainable tail starts, as `vgloc train`.
    #[arg(long, value_enum, default_value_t = TrainBackbone::LastStage)]
    pub train_backbone: TrainBackbone,
    /// A node to cut at instead (`vgloc train --train-from`).
    #[arg(long, value_name = "NODE")]
    pub train_from: Option<String>,
    /// Triplets (query, positive, negatives) per step.
    #[arg(long, default_value_t = 4)]
    pub train_batch_size: usize,
    /// Negatives per query.
    #[arg(long, default_value_t = 10)]
    pub negs_num_per_query: usize,
    /// Timed steps (after two untimed ones).
    #[arg(long, default_value_t = 10)]
    pub steps: usize,
    /// Maps described forward-only (timed once, after one untimed batch).
    #[arg(long, default_value_t = 256)]
    pub describe: usize,
}

/// A value the CLI resolves from its flags when the harness asks for it.
pub type Lazy<T> = Box<dyn FnOnce() -> Result<T>>;

/// What `vgloc bench train` takes from the flags it shares with `vgloc train`, resolved by
/// the CLI when the harness needs each (after the engine's and the step counts' checks,
/// the model's cut before the aggregator), so errors and warnings come in the same order as
/// when the harness read the flags itself.
pub struct Shared {
    /// The model card: the sidecar with the preprocessing flags applied.
    pub card: Lazy<ModelCard>,
    /// The head (`--aggregator` and its options).
    pub head: Lazy<AggregatorSpec>,
    /// The seed of the random maps and of the initial weights (`--seed`).
    pub seed: u64,
    /// Sequence units (`--seq-len F`, the sequence aggregator and its layer), if any.
    pub seq: Lazy<Option<SeqTraining>>,
}

/// What `vgloc bench train` measured.
#[derive(Debug, Serialize)]
pub struct TrainSpeed {
    /// The node the tail starts at.
    pub from: String,
    /// The cut tensor's shape (C, H, W).
    pub cut: [usize; 3],
    /// Trainable values: tail, head.
    pub params: [usize; 2],
    /// Maps per step.
    pub maps_per_step: usize,
    /// Frames per unit (1: single images).
    pub frames: usize,
    /// The sequence aggregator and its layer, when units are sequences.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sequence: Option<String>,
    /// Median seconds per step.
    pub step_s: f64,
    /// Peak resident memory of the steps above what the process held before them, MB
    /// (Linux; none elsewhere).
    pub step_peak_mb: Option<f64>,
    /// Seconds per map described forward-only.
    pub describe_s_per_map: f64,
    /// Worker threads.
    pub threads: usize,
}

/// Runs `vgloc bench train`.
pub fn run(a: BenchTrainArgs, shared: Shared) -> Result<()> {
    let r = measure(&a, shared)?;
    outln!("{}", serde_json::to_string(&r)?)?;
    Ok(())
}

/// Measures the steps and descriptors `a` describes.
pub fn measure(a: &BenchTrainArgs, shared: Shared) -> Result<TrainSpeed> {
    engine::available()?;
    ensure!(
        a.steps >= 1 && a.describe >= 1,
        "--steps and --describe must be ≥ 1"
    );
    let training = (shared.seq)()?;
    let seq = training.as_ref();
    let frames = seq.map_or(1, |s| s.window.len);
    let cut = Cut::load(a, shared.card)?;
    let (c, h, w) = cut.shape;
    let per_query = 2 + a.negs_num_per_query;
    let units = a.train_batch_size * per_query;
    let n = units * frames;
    let mut rng = Rng::new(shared.seed);
    let random_map =
        |rng: &mut Rng| FeatureMap::new(c, h, w, (0..c * h * w).map(|_| rng.normal()).collect());
    let maps: Vec<FeatureMap> = (0..n)
        .map(|_| random_map(&mut rng))
        .collect::<Result<_>>()?;
    let tail = cut.split.as_ref().map(|s| &s.tail);
    let mut values = tail.map_or(Vec::new(), |t| t.initial());
    let through = match tail {
        Some(t) => engine::run_tail(t, &values, &maps)?,
        None => maps.clone(),
    };
    let mut head = (shared.head)()?.build(&through)?;
    let mut layer = match seq {
        Some(s) => {
            s.check(matches!(head, Aggregator::Netvlad(_)))?;
            let dim = crate::train::sequences::frame_dim(&head, &through[0])?;
            s.initial_layer(dim, through[0].channels, shared.seed)?
        }
        None => None,
    };
    let slots = triplet_slots(a.train_batch_size, a.negs_num_per_query);
    let layout = net_of(
        &head,
        tail.map(|t| (t, values.as_slice())),
        seq,
        layer.as_ref(),
    )
    .layout();
    let trained = layout.len() - layout.group("tail").len();
    let mut optimizer =
        Optimizer::new(OptimKind::Adam, 1e-3, layout.clone()).with_group_lr("tail", 1e-5);
    let before = rss_bytes();
    reset_peak_rss();
    let mut times = Vec::new();
    for i in 0..a.steps + 2 {
        let started = Instant::now();
        let net = net_of(
            &head,
            tail.map(|t| (t, values.as_slice())),
            seq,
            layer.as_ref(),
        );
        let mut p = net.values();
        let (_, grad) = engine::loss_and_grad(net, &maps, &slots, 0.1, slots.len())?;
        optimizer.step(&layout, &mut p, &grad)?;
        NetMut {
            head: &mut head,
            layer: layer.as_mut(),
            tail: tail.is_some().then_some(&mut values),
        }
        .set(&layout, &p)?;
        if i >= 2 {
            times.push(started.elapsed().as_secs_f64());
        }
    }
    let step_peak_mb = peak_rss_bytes()
        .zip(before)
        .map(|(p, b)| (p as f64 - b as f64) / (1 << 20) as f64);
    times.sort_by(f64::total_cmp);
    let many: Vec<FeatureMap> = (0..a.describe * frames)
        .map(|_| random_map(&mut rng))
        .collect::<Result<_>>()?;
    let net = net_of(
        &head,
        tail.map(|t| (t, values.as_slice())),
        seq,
        layer.as_ref(),
    );
    let describe = describe_seconds(net, &many, frames)?;
    Ok(TrainSpeed {
        from: cut.node,
        cut: [c, h, w],
        params: [values.len(), trained],
        maps_per_step: n,
        frames,
        sequence: seq.map(|s| match &layer {
            Some(l) => format!("{} + {}", s.aggregator, l.label()),
            None => s.aggregator.to_string(),
        }),
        step_s: times[times.len() / 2],
        step_peak_mb,
        describe_s_per_map: describe,
        threads: rayon::current_num_threads(),
    })
}

/// What a step trains: the head, after the tail at `tail`'s values, over `seq`'s units.
/// A batch's triplets: `batch` units of (query, positive, negatives) in a row, one triplet
/// per negative.
fn triplet_slots(batch: usize, negatives: usize) -> Vec<TripletSlots> {
    let per_query = 2 + negatives;
    (0..batch)
        .flat_map(|t| {
            (0..negatives).map(move |k| [t * per_query, t * per_query + 1, t * per_query + 2 + k])
        })
        .collect()
}

/// Seconds per map of the engine's forward over `many` (units of `frames` maps), after a
/// warm-up batch: with or without a tail, what mining and validation run when one trains
/// (without one, training describes with the service's code).
fn describe_seconds(net: Net, many: &[FeatureMap], frames: usize) -> Result<f64> {
    let warm = (32 * frames).min(many.len());
    engine::describe_through_tail(net, &many[..warm])?;
    let started = Instant::now();
    engine::describe_through_tail(net, many)?;
    Ok(started.elapsed().as_secs_f64() / many.len() as f64)
}

fn net_of<'a>(
    head: &'a Aggregator,
    tail: Option<(&'a Tail, &'a [f32])>,
    seq: Option<&SeqTraining>,
    layer: Option<&'a SeqLayer>,
) -> Net<'a> {
    Net {
        head,
        tail,
        seq: seq.map(|s| SeqNet {
            kind: s.aggregator,
            frames: s.window.len,
            layer,
        }),
    }
}

/// Where the engine's input comes from: the cut of a fine-tuned backbone (its tail trains)
/// or the frozen backbone's own output.
struct Cut {
    node: String,
    split: Option<finetune::Split>,
    shape: (usize, usize, usize),
}

impl Cut {
    fn load(a: &BenchTrainArgs, card: Lazy<ModelCard>) -> Result<Cut> {
        let model = finetune::read_model(&a.model)?;
        let node = finetune::cut_node(&model, a.train_backbone, a.train_from.as_deref())?;
        let card = card()?;
        let opts = RuntimeOptions {
            choice: Default::default(),
            threads: Threads::fixed(0),
        };
        let (split, backbone) = match &node {
            Some(node) => {
                let split = finetune::prepare(model, node)?;
                let prefix = finetune::write_prefix(
                    &split,
                    &std::env::temp_dir().join(format!("vgloc-bench-train-{}", std::process::id())),
                )?;
                let card = ModelCard {
                    channels: None,
                    stride: None,
                    ..card
                };
                let loaded = crate::query::load_backbone(&prefix, card, &opts);
                let _ = std::fs::remove_file(&prefix);
                (Some(split), loaded?.0)
            }
            None => (None, crate::query::load_backbone(&a.model, card, &opts)?.0),
        };
        // The cut's shape: the prefix (or the backbone) on one blank image.
        let blank = vec![0f32; backbone.preprocess().input_len()];
        let Some(BackboneOutput::FeatureMap(m)) = backbone.run(&blank, 1)?.pop() else {
            anyhow::bail!("the model does not output a feature map");
        };
        Ok(Cut {
            node: node.unwrap_or_else(|| "none (frozen backbone)".into()),
            split,
            shape: (m.channels, m.height, m.width),
        })
    }
}
