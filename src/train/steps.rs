//! One epoch's loops and steps for [`super::run::train`]: a triplet loop mines under the
//! current weights and steps through its triplets' batches; a place loop draws its queries'
//! places and steps through batches of P places with the multi-similarity loss. Either
//! step gathers its images' maps (cached or augmented) and makes one optimiser step.

use anyhow::{bail, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;

use super::augmented_maps::{Augmented, Source};
use super::backbone_cut::Tail;
use super::engine::{self, Objective, StepLoss, TripletSlots};
use super::mining::{mine, Described, MiningSet, Triplet};
use super::net::{Net, NetMut, SeqNet};
use super::places::{self, Item};
use super::run::{LoopOptions, TrainState};
use super::units::{describe, SplitMaps};
use crate::model::FeatureMap;
use crate::rng::Rng;

/// What one epoch's steps add up to.
#[derive(Default)]
pub struct Totals {
    /// Sum of the steps' losses.
    pub loss: f64,
    /// Steps.
    pub steps: usize,
    /// Triplets trained on.
    pub triplets: usize,
    /// Pairs the multi-similarity miner kept.
    pub pairs: usize,
}

/// What every loop of an epoch works on.
pub struct LoopCtx<'a> {
    /// The fine-tuned backbone tail.
    pub tail: Option<&'a Tail>,
    /// The training split's maps.
    pub train: &'a SplitMaps,
    /// Its kept queries' positives.
    pub set: &'a MiningSet,
    /// The loop's settings.
    pub opts: &'a LoopOptions,
    /// The progress bar's label.
    pub label: &'a str,
    /// The 1-based epoch (with the step, it seeds the step's dropout masks).
    pub epoch: usize,
}

/// Mixed into the seed of each step's dropout masks (its own stream: mining and batches
/// draw exactly what they drew before dropout existed).
const DROPOUT_STREAM: u64 = 0xD60_F0A7;

/// Augmented maps' source, its random stream and the seconds spent.
pub type Augmenting<'a, 'b> = Option<&'b mut (&'a Augmented<'a>, Rng, f64)>;

/// One mining loop: triplets mined under the current weights, then their batches' steps.
pub fn triplet_loop(
    state: &mut TrainState,
    ctx: &LoopCtx,
    rng: &mut Rng,
    mut aug: Augmenting<'_, '_>,
    totals: &mut Totals,
) -> Result<()> {
    let (set, train, opts) = (ctx.set, ctx.train, ctx.opts);
    let (head, values) = (state.head.clone(), state.tail.clone());
    let layer = state.layer.clone();
    let net = Net {
        head: &head,
        tail: ctx.tail.zip(values.as_deref()),
        seq: state.seq.map(|(kind, frames)| SeqNet {
            kind,
            frames,
            layer: layer.as_ref(),
        }),
    };
    let mut described = |db: &[usize], q: &[usize]| -> Result<Described> {
        let qids: Vec<usize> = q.iter().map(|&k| set.query_ids[k]).collect();
        let database = describe(net, &train.database, &train.db_units, db)?;
        let queries = describe(net, &train.queries, &train.q_units, &qids)?;
        let dim = queries.len() / q.len().max(1);
        Ok(Described {
            dim,
            database,
            queries,
        })
    };
    let mined = mine(set, &opts.mining, rng, &mut state.neg_cache, &mut described)?;
    let batches: Vec<&[Triplet]> = mined.chunks_exact(opts.train_batch_size).collect();
    let bar = progress(opts.progress, batches.len(), ctx.label);
    for batch in batches {
        totals.loss += triplet_step(state, ctx, totals.steps, batch, aug.as_deref_mut())?;
        totals.steps += 1;
        totals.triplets += batch.len() * opts.mining.negs_num_per_query;
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(())
}

/// One loop of multi-similarity training: the loop's queries as places, P per step.
pub fn place_loop(
    state: &mut TrainState,
    ctx: &LoopCtx,
    rng: &mut Rng,
    mut aug: Augmenting<'_, '_>,
    totals: &mut Totals,
) -> Result<()> {
    let (set, opts) = (ctx.set, ctx.opts);
    let rate = opts.mining.cache_refresh_rate.min(set.len());
    let queries = rng.sample_indices(set.len(), rate);
    let drawn = places::draw_places(set, &queries, opts.images_per_place, rng);
    let batches: Vec<&[places::Place]> = drawn.chunks_exact(opts.train_batch_size).collect();
    let bar = progress(opts.progress, batches.len(), ctx.label);
    for batch in batches {
        let items = places::items_of(batch);
        let labels = places::pair_labels(&items, set, ctx.train);
        let maps = batch_maps(state, ctx, &items, aug.as_deref_mut())?;
        let objective = Objective::MultiSimilarity {
            labels: &labels,
            ms: opts.ms,
        };
        let step = apply_step(state, ctx, totals.steps, &maps, &objective)?;
        totals.loss += step.loss;
        totals.steps += 1;
        totals.pairs += step.pairs.0 + step.pairs.1;
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(())
}

/// The maps of a batch's `items` (unit after unit): cached, or augmented afresh.
fn batch_maps(
    state: &TrainState,
    ctx: &LoopCtx,
    items: &[Item],
    augmented: Augmenting<'_, '_>,
) -> Result<Vec<FeatureMap>> {
    let (set, train) = (ctx.set, ctx.train);
    let source = |it: &Item| match *it {
        Item::Query(q) => Source::Query(set.query_ids[q]),
        Item::Db(d) => Source::Database(d),
    };
    Ok(match augmented {
        Some(_) if state.seq.is_some() => {
            bail!("--augment is not available with --seq-len yet")
        }
        Some((a, rng, seconds)) => {
            let sources: Vec<Source> = items.iter().map(source).collect();
            let caches = (&train.database, &train.queries);
            let (maps, took) = a.step_maps(&sources, caches, rng)?;
            *seconds += took;
            maps
        }
        None => items
            .par_iter()
            .flat_map_iter(|it| {
                let (units, cache) = match source(it) {
                    Source::Query(r) => (&train.q_units[r], &train.queries),
                    Source::Database(d) => (&train.db_units[d], &train.database),
                };
                units.iter().map(|&f| cache.get(f))
            })
            .collect(),
    })
}

/// Optimiser step `n` of the epoch: `objective` over `maps` under the state's current
/// weights.
fn apply_step(
    state: &mut TrainState,
    ctx: &LoopCtx,
    n: usize,
    maps: &[FeatureMap],
    objective: &Objective,
) -> Result<StepLoss> {
    let net = Net::of(state, ctx.tail, false);
    let (layout, mut p) = (net.layout(), net.values());
    let seed = Rng::derive(ctx.opts.seed ^ DROPOUT_STREAM, (ctx.epoch << 32 | n) as u64).next_u64();
    let step = engine::objective_and_grad(net, maps, objective, Some(seed))?;
    state.optimizer.step(&layout, &mut p, &step.grad)?;
    NetMut {
        head: &mut state.head,
        layer: state.layer.as_mut(),
        tail: state.tail.as_mut(),
    }
    .set(&layout, &p)?;
    Ok(step)
}

/// One optimiser step on `batch`; returns its loss (sum over triplets / their number).
fn triplet_step(
    state: &mut TrainState,
    ctx: &LoopCtx,
    n: usize,
    batch: &[Triplet],
    augmented: Augmenting<'_, '_>,
) -> Result<f64> {
    let mut items: Vec<Item> = batch
        .iter()
        .flat_map(|t| {
            std::iter::once(Item::Query(t.query))
                .chain(std::iter::once(Item::Db(t.positive)))
                .chain(t.negatives.iter().map(|&n| Item::Db(n)))
        })
        .collect();
    items.sort_unstable();
    items.dedup();
    let maps = batch_maps(state, ctx, &items, augmented)?;
    let slot = |it: Item| items.binary_search(&it).expect("item of the batch");
    let slots: Vec<TripletSlots> = batch
        .iter()
        .flat_map(|t| {
            let (q, p) = (slot(Item::Query(t.query)), slot(Item::Db(t.positive)));
            t.negatives.iter().map(move |&n| [q, p, slot(Item::Db(n))])
        })
        .collect();
    let objective = Objective::Triplet {
        triplets: &slots,
        margin: ctx.opts.margin,
        count: batch.len() * ctx.opts.mining.negs_num_per_query,
    };
    Ok(apply_step(state, ctx, n, &maps, &objective)?.loss)
}

fn progress(show: bool, len: usize, label: &str) -> ProgressBar {
    if !show {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len as u64);
    if let Ok(style) = ProgressStyle::with_template("{msg} [{bar:30}] {pos}/{len} steps eta {eta}")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(label.to_string());
    bar
}
