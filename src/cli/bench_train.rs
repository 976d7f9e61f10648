//! `vgloc bench train`: the training engine's cost on a real model's cut — optimiser steps
//! (forward, backward, Adam over the tail and the head) and forward-only descriptors (what
//! mining and validation run) — on random maps of the cut's shape, for a side-by-side with
//! PyTorch (`bench/train_speed.py`, `bench/train-speed.sh`).

use anyhow::{ensure, Context, Result};
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

use super::args::{AggregatorArgs, PreprocessArgs};
use crate::model::runtime::{BackboneOutput, RuntimeOptions, Threads};
use crate::model::FeatureMap;
use crate::rng::Rng;
use crate::train::engine::{self, TripletSlots};
use crate::train::net::Net;
use crate::train::finetune::{self, TrainBackbone};
use crate::train::optim::{OptimKind, Optimizer};
use crate::train::params::{params, set_params};

/// `vgloc bench train` arguments.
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
    #[command(flatten)]
    pub preprocess: PreprocessArgs,
    #[command(flatten)]
    pub aggregator: AggregatorArgs,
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
    /// Median seconds per step.
    pub step_s: f64,
    /// Seconds per map described forward-only.
    pub describe_s_per_map: f64,
    /// Worker threads.
    pub threads: usize,
}

/// Runs `vgloc bench train`.
pub fn run(a: BenchTrainArgs) -> Result<()> {
    let r = measure(&a)?;
    outln!("{}", serde_json::to_string(&r)?)?;
    Ok(())
}

/// Measures the steps and descriptors `a` describes.
pub fn measure(a: &BenchTrainArgs) -> Result<TrainSpeed> {
    engine::available()?;
    ensure!(
        a.steps >= 1 && a.describe >= 1,
        "--steps and --describe must be ≥ 1"
    );
    let model = finetune::read_model(&a.model)?;
    let node = finetune::cut_node(&model, a.train_backbone, a.train_from.as_deref())?
        .context("--train-backbone none has no tail to time")?;
    let split = finetune::prepare(model, &node)?;
    // The cut's shape: the prefix on one blank image.
    let prefix = finetune::write_prefix(
        &split,
        &std::env::temp_dir().join(format!("vgloc-bench-train-{}", std::process::id())),
    )?;
    let card = crate::model::ModelCard {
        channels: None,
        stride: None,
        ..a.preprocess.card_for(&a.model)?
    };
    let opts = RuntimeOptions {
        choice: Default::default(),
        threads: Threads::fixed(0),
    };
    let loaded = crate::query::load_backbone(&prefix, card, &opts);
    let _ = std::fs::remove_file(&prefix);
    let backbone = loaded?.0;
    let blank = vec![0f32; backbone.preprocess().input_len()];
    let Some(BackboneOutput::FeatureMap(m)) = backbone.run(&blank, 1)?.pop() else {
        anyhow::bail!("the prefix does not output a feature map");
    };
    let (c, h, w) = (m.channels, m.height, m.width);
    let per_query = 2 + a.negs_num_per_query;
    let n = a.train_batch_size * per_query;
    let mut rng = Rng::new(a.aggregator.seed);
    let random_map =
        |rng: &mut Rng| FeatureMap::new(c, h, w, (0..c * h * w).map(|_| rng.normal()).collect());
    let maps: Vec<FeatureMap> = (0..n)
        .map(|_| random_map(&mut rng))
        .collect::<Result<_>>()?;
    let tail = &split.tail;
    let mut values = tail.initial();
    let through = engine::run_tail(tail, &values, &maps)?;
    let mut head = a.aggregator.spec()?.build(&through)?;
    let slots: Vec<TripletSlots> = (0..a.train_batch_size)
        .flat_map(|t| {
            (0..a.negs_num_per_query)
                .map(move |k| [t * per_query, t * per_query + 1, t * per_query + 2 + k])
        })
        .collect();
    let n_head = params(&head).len();
    let mut optimizer =
        Optimizer::new(OptimKind::Adam, 1e-3, n_head + values.len()).with_lr_from(n_head, 1e-5);
    let mut times = Vec::new();
    for i in 0..a.steps + 2 {
        let started = Instant::now();
        let net = Net {
            tail: Some((tail, &values)),
            ..Net::head(&head)
        };
        let (_, grad) = engine::loss_and_grad(net, &maps, &slots, 0.1, slots.len())?;
        let mut p = params(&head);
        p.extend_from_slice(&values);
        optimizer.step(&mut p, &grad);
        set_params(&mut head, &p[..n_head])?;
        values.copy_from_slice(&p[n_head..]);
        if i >= 2 {
            times.push(started.elapsed().as_secs_f64());
        }
    }
    times.sort_by(f64::total_cmp);
    let many: Vec<FeatureMap> = (0..a.describe)
        .map(|_| random_map(&mut rng))
        .collect::<Result<_>>()?;
    let net = Net {
        tail: Some((tail, &values)),
        ..Net::head(&head)
    };
    engine::describe_through_tail(net, &many[..many.len().min(32)])?;
    let started = Instant::now();
    engine::describe_through_tail(net, &many)?;
    let describe = started.elapsed().as_secs_f64() / many.len() as f64;
    Ok(TrainSpeed {
        from: node,
        cut: [c, h, w],
        params: [values.len(), n_head],
        maps_per_step: n,
        step_s: times[times.len() / 2],
        describe_s_per_map: describe,
        threads: rayon::current_num_threads(),
    })
}
