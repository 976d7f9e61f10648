//! One `vgloc train` job from start to end: the backbone (cut when fine-tuning), the
//! feature-map caches, the start (or the resume state), the loop with its per-epoch log and
//! files, and the test split's scores.

use anyhow::{ensure, Context, Result};
use std::io::Write as _;
use std::path::PathBuf;
use std::sync::Arc;

use super::backbone_cut::Tail;
use super::cache::{self, MapCache};
use super::file::{self, HeadFile, HEAD_FORMAT};
use super::finetune::{self, Split};
use super::mining::MiningSet;
use super::net::{self, Net};
use super::run::{self, TrainState};
use super::splits::load_maps;
use super::units::SplitMaps;
use super::{
    augmented_maps, engine, initial_head, log_path, resume, sequences, state_path, TestScores,
    TrainJob, TrainOutcome,
};
use crate::aggregate::{Aggregator, AggregatorKind};
use crate::model::{Backbone, ModelCard};
use crate::query::load_backbone;
use crate::sequence::layers::SeqLayer;

/// Runs a training job: caches, initial head (or the resume state), loop, head file.
pub fn train(job: &TrainJob) -> Result<TrainOutcome> {
    check(job)?;
    let (split, backbone, sha) = backbone_of(job)?;
    let tail = split.as_ref().map(|s| &s.tail);
    let mut budget = job.cache_mb.saturating_mul(1_000_000);
    let mut cached = |paths: Vec<PathBuf>, label: &str| -> Result<MapCache> {
        let label = if job.opts.progress { label } else { "" };
        let c = cache::extract(backbone.as_ref(), &paths, label, budget)?;
        budget = budget.saturating_sub(c.bytes());
        Ok(c)
    };
    let train = load_maps(job, "train", &mut cached)?;
    // Trained on the map's mean, SALAD would be served on the class token: refuse.
    ensure!(
        !(job.head.kind == AggregatorKind::Salad && train.database.tokens_dropped()),
        "SALAD takes DINOv2's class token (this backbone's output cls) as its global token, \
         which vgloc train does not carry yet: train it on a backbone without that output \
         (models build dinov2-... --dinov2-output patches), whose maps' mean it then uses in \
         training and in serving alike"
    );
    let val = load_maps(job, "val", &mut cached)?;
    let soft = job.opts.val_positive_dist;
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
    let cache_bytes = check_caches(job, &train, &val)?;
    let state = match job.resume {
        true => resume::load(job, &sha, tail)?,
        false => start(job, tail, &train, &val, set.len())?,
    };
    let channels = match tail {
        Some(t) => engine::run_tail(t, &t.initial(), &[train.database.get(0)])?[0].channels,
        None => train.database.channels(),
    };
    tracing::info!(
        head = %state.head.label(),
        "initial validation R@1 {:.1}, R@5 {:.1}",
        state.initial.0,
        state.initial.1
    );
    let saver = HeadSaver {
        job,
        split: split.as_ref(),
        sha: &sha,
        channels,
        seq: state.seq,
    };
    let mut on_epoch = |s: &TrainState| -> Result<()> {
        let line = s.history.last().expect("an epoch was logged");
        log_epoch(job, line)?;
        saver.save(&s.best_head, s.best_tail.as_deref(), s.best_layer.as_ref())?;
        let tmp = state_path(&job.out).with_extension("tmp");
        std::fs::write(&tmp, serde_json::to_vec(&(&sha, s))?)?;
        std::fs::rename(&tmp, state_path(&job.out))?;
        Ok(())
    };
    let initial = match job.resume {
        true => None,
        false => Some((state.head.clone(), state.layer.clone())),
    };
    let augmented = augmented(job, backbone.as_ref(), &train, cache_bytes)?;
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
    saver.save(
        &state.best_head,
        state.best_tail.as_deref(),
        state.best_layer.as_ref(),
    )?;
    drop((train, val));
    let test = match (
        job.test && job.dataset.join("images/test").is_dir(),
        initial,
    ) {
        (true, Some(initial)) => {
            let test = load_maps(job, "test", &mut cached)?;
            Some(score_test(job, tail, &state, initial, &test)?)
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

/// The augmented queries' maps under `--augment`, in what the cache budget leaves.
fn augmented<'a>(
    job: &TrainJob,
    backbone: &'a dyn Backbone,
    train: &'a SplitMaps,
    cache_bytes: usize,
) -> Result<Option<augmented_maps::Augmented<'a>>> {
    let Some(a) = job.augment else {
        return Ok(None);
    };
    let budget = job
        .cache_mb
        .saturating_mul(1_000_000)
        .saturating_sub(cache_bytes);
    Ok(Some(augmented_maps::Augmented::new(
        a,
        backbone,
        &train.db_records,
        &train.q_records,
        budget,
    )?))
}

/// Refuses what the job cannot run before anything is read.
fn check(job: &TrainJob) -> Result<()> {
    engine::available()?;
    job.opts.check()?;
    if let Some(s) = &job.seq {
        s.check(job.head.kind == AggregatorKind::Netvlad)?;
        ensure!(
            job.augment.is_none(),
            "--augment is not available with --seq-len yet"
        );
    }
    Ok(())
}

/// The backbone whose maps are cached (the prefix of the cut when fine-tuning), the cut, and
/// the sha256 of the model file the job names.
fn backbone_of(job: &TrainJob) -> Result<(Option<Split>, Arc<dyn Backbone>, String)> {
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
    let Some(s) = &split else {
        let (backbone, sha) = load_backbone(&job.model, job.card.clone(), &job.runtime)?;
        return Ok((None, backbone, sha));
    };
    // The runtime caches the prefix's output, the tail's input.
    let prefix = finetune::write_prefix(s, &job.out)?;
    let card = ModelCard {
        channels: None,
        stride: None,
        ..job.card.clone()
    };
    let loaded = load_backbone(&prefix, card, &job.runtime);
    let _ = std::fs::remove_file(&prefix);
    let sha = crate::model::zoo::sha256_file(&job.model)?;
    Ok((split, loaded?.0, sha))
}

/// Refuses splits whose maps disagree on channels, and logs the caches' size (returned).
fn check_caches(job: &TrainJob, train: &SplitMaps, val: &SplitMaps) -> Result<usize> {
    let caches = [&train.database, &train.queries, &val.database, &val.queries];
    let cut_channels = train.database.channels();
    for c in &caches[1..] {
        ensure!(
            c.channels() == cut_channels,
            "feature maps disagree on channels between splits: {} vs {cut_channels}",
            c.channels()
        );
    }
    let cache_bytes: usize = caches.iter().map(|c| c.bytes()).sum();
    tracing::info!(
        "feature-map cache: {} maps, {:.1} MB as f16 (budget --cache-mb {})",
        caches.iter().map(|c| c.len()).sum::<usize>(),
        cache_bytes as f64 / 1e6,
        job.cache_mb
    );
    Ok(cache_bytes)
}

/// A fresh run's state: the initial head on what the tail (at its initial values) gives,
/// the sequence layer when units are sequences, validated once.
fn start(
    job: &TrainJob,
    tail: Option<&Tail>,
    train: &SplitMaps,
    val: &SplitMaps,
    queries: usize,
) -> Result<TrainState> {
    let (head, first) = match tail {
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
    TrainState::new(head, tail, seq, queries, val, &job.opts)
}

/// Writes the head file; it names the backbone it describes (the fine-tuned one when there
/// is one, written beside it).
struct HeadSaver<'a> {
    job: &'a TrainJob,
    split: Option<&'a Split>,
    sha: &'a str,
    channels: usize,
    seq: Option<(crate::sequence::SeqAggregator, usize)>,
}

impl HeadSaver<'_> {
    fn save(
        &self,
        agg: &Aggregator,
        values: Option<&[f32]>,
        layer: Option<&SeqLayer>,
    ) -> Result<()> {
        let job = self.job;
        let (model_sha256, backbone) = match (self.split, values) {
            (Some(s), Some(v)) => (
                finetune::save(s, v, &job.card, &job.out)?,
                Some(finetune::backbone_path(&job.out)),
            ),
            _ => (self.sha.to_string(), None),
        };
        HeadFile {
            format: HEAD_FORMAT.into(),
            aggregator: agg.clone(),
            channels: self.channels,
            model_sha256: Some(model_sha256),
            source: format!("vgloc train on {}", job.dataset.display()),
            backbone: backbone.and_then(|p| Some(p.file_name()?.to_string_lossy().to_string())),
            sequence: self.seq.map(|(aggregator, frames)| file::SeqHeadPart {
                aggregator,
                frames,
                layer: layer.cloned(),
            }),
        }
        .save(&job.out)
    }
}

/// The epoch's line in the log (tracing) and in `HEAD.log.jsonl`.
fn log_epoch(job: &TrainJob, line: &run::EpochLog) -> Result<()> {
    tracing::info!(
        "epoch {}: loss {:.4} over {}, val R@1 {:.1} R@5 {:.1}{} ({:.1} s{})",
        line.epoch,
        line.loss,
        match job.opts.loss {
            run::LossKind::Triplet => format!("{} triplets", line.triplets),
            run::LossKind::MultiSimilarity => format!("{} mined pairs", line.pairs),
        },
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
    Ok(())
}

/// The test split's recalls of the head training started from and of the best one, also
/// written as the log's last line.
fn score_test(
    job: &TrainJob,
    tail: Option<&Tail>,
    state: &TrainState,
    (initial, initial_layer): (Aggregator, Option<SeqLayer>),
    test: &SplitMaps,
) -> Result<TestScores> {
    let start = tail.map(Tail::initial);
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
        initial: run::recalls(initial_net, test)?,
        best: run::recalls(Net::of(state, tail, true), test)?,
        queries: test.q_units.len(),
    };
    let mut log = std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(log_path(&job.out))?;
    writeln!(log, "{}", serde_json::json!({ "test": &scores }))?;
    Ok(scores)
}
