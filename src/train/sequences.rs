//! Training on sequences (`vgloc train --seq-len F`, thesis chapter 6, seq2seq): each split's
//! database and query frames are cut into the windows `index --seq-len` builds (same frame
//! order, routes and gap rule); a unit is a window of F frames.
//!
//! Positives: a database sequence is a *hard* positive of a query sequence (a best-positive
//! candidate) when their centre frames are within `--train-positives-dist`; it is a *soft*
//! positive (never a negative) and a validation positive when any of its frames is within
//! the soft / validation distance of any query frame — thesis §5.1's rule, the one `eval
//! --mode seq2seq` scores with.

use anyhow::{ensure, Context, Result};

use super::cache::MapCache;
use super::mining::MiningSet;
use super::run::SplitMaps;
use crate::aggregate::Aggregator;
use crate::dataset::{positives_within, ImageRecord};
use crate::model::FeatureMap;
use crate::sequence::eval::{frame_positives, unit_positives, Truth};
use crate::sequence::layers::{Encoder, EncoderShape, NonLocal, NonLocalMode, SeqInit, SeqLayer};
use crate::sequence::{build_sequences, SeqAggregator, Sequences, WindowOptions};

/// The sequence flags of a training run.
#[derive(Debug, Clone)]
pub struct SeqTraining {
    /// How frames are ordered and cut (F = `window.len`).
    pub window: WindowOptions,
    /// The sequence aggregator trained with the head.
    pub aggregator: SeqAggregator,
    /// `fc`'s output dimension [default: the frame descriptor's].
    pub fc_dim: Option<usize>,
    /// The transformer's attention heads.
    pub heads: usize,
    /// The transformer's encoder blocks.
    pub blocks: usize,
    /// The transformer's MLP units [default: 4 × the token dimension].
    pub ff: Option<usize>,
    /// How `fc` and `transformer` start.
    pub init: SeqInit,
    /// `seqvlad`: non-local blocks before it, with their bottleneck channels and residual
    /// weight.
    pub nonlocal: Option<(NonLocalMode, usize, f32)>,
}

impl SeqTraining {
    /// Checks the window and that the aggregator can be trained on this head.
    pub fn check(&self, head_is_netvlad: bool) -> Result<()> {
        self.window.validate()?;
        ensure!(
            self.aggregator != SeqAggregator::Seqvlad || head_is_netvlad,
            "--seq-aggregator seqvlad trains NetVLAD over all frames: use --aggregator netvlad"
        );
        ensure!(
            self.fc_dim != Some(0) && self.ff != Some(0) && self.blocks >= 1,
            "--seq-fc-dim, --seq-ff and --seq-blocks must be at least 1"
        );
        ensure!(
            self.nonlocal.is_none() || self.aggregator == SeqAggregator::Seqvlad,
            "--seq-nonlocal runs before SeqVLAD: use --seq-aggregator seqvlad (got {})",
            self.aggregator
        );
        Ok(())
    }

    /// The layer `fc` and `transformer` start from, for frame descriptors of `dim` values,
    /// or `seqvlad`'s non-local blocks for maps of `channels` (none for the others).
    pub fn initial_layer(
        &self,
        dim: usize,
        channels: usize,
        seed: u64,
    ) -> Result<Option<SeqLayer>> {
        let f = self.window.len;
        Ok(match self.aggregator {
            SeqAggregator::Fc => Some(SeqLayer::fc(
                f,
                dim,
                self.fc_dim.unwrap_or(dim),
                self.init,
                seed,
            )?),
            SeqAggregator::Transformer => {
                let shape = EncoderShape {
                    frames: f,
                    dim,
                    heads: self.heads,
                    blocks: self.blocks,
                    ff: self.ff.unwrap_or(4 * dim),
                };
                Some(SeqLayer::Transformer(Encoder::new(shape, self.init, seed)?))
            }
            SeqAggregator::Seqvlad => match self.nonlocal {
                Some((mode, inner, residual)) => Some(SeqLayer::NonLocal(NonLocal::new(
                    mode, channels, inner, residual, seed,
                )?)),
                None => None,
            },
            _ => None,
        })
    }

    /// Cuts a split's frames into sequences; a split without any is an error naming it.
    pub fn cut(&self, records: Vec<ImageRecord>, what: &str) -> Result<Sequences> {
        build_sequences(records, &self.window)
            .with_context(|| format!("cutting the {what} frames into sequences"))
    }
}

/// A split's sequences and their frames' maps, validation positives within `dist` metres
/// (§5.1).
pub fn split_maps(
    db: Sequences,
    database: MapCache,
    q: Sequences,
    queries: MapCache,
    dist: f64,
) -> Result<SplitMaps> {
    let fpos = frame_positives(&db.frames, &q.frames, &Truth::Radius(dist))?;
    let positives = unit_positives(&fpos, &q.windows, &db.windows, db.frames.len());
    Ok(SplitMaps {
        db_records: db.frames,
        database,
        q_records: q.frames,
        queries,
        db_units: db.windows,
        q_units: q.windows,
        positives,
    })
}

/// The mining set of sequence units: hard positives by centre frames within `hard` metres,
/// soft positives by any frame pair within `soft` metres.
pub fn mining_set(train: &SplitMaps, hard: f64, soft: f64) -> Result<MiningSet> {
    let centre = |r: &[ImageRecord], units: &[Vec<usize>]| -> Vec<ImageRecord> {
        units.iter().map(|u| r[u[u.len() / 2]].clone()).collect()
    };
    let hard_all = positives_within(
        &centre(&train.db_records, &train.db_units),
        &centre(&train.q_records, &train.q_units),
        hard,
    );
    let fpos = frame_positives(
        &train.db_records,
        &train.q_records,
        &Truth::Radius(soft.max(hard)),
    )?;
    let soft_all = unit_positives(
        &fpos,
        &train.q_units,
        &train.db_units,
        train.db_records.len(),
    );
    MiningSet::from_positives(train.db_units.len(), hard_all, soft_all, (hard, soft)).map_err(
        |_| {
            anyhow::anyhow!(
            "no training query sequence has a database sequence whose centre is within {hard} m \
             (--train-positives-dist): nothing to train on ({} query, {} database sequences)",
            train.q_units.len(),
            train.db_units.len()
        )
        },
    )
}

/// The frame descriptor's dimension `head` gives on `map`.
pub fn frame_dim(head: &Aggregator, map: &FeatureMap) -> Result<usize> {
    Ok(head.aggregate(map)?.len())
}
