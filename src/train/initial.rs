//! The head a run starts from.

use anyhow::{bail, ensure, Context, Result};

use super::cache::MapCache;
use super::FcInit;
use crate::aggregate::{Aggregator, AggregatorKind, AggregatorSpec, Gem, Linear};

/// Local features sampled per image for the NetVLAD k-means initialisation (as DVGB).
const FEATURES_PER_IMAGE: usize = 100;

/// The head training starts from: GeM with the spec's p (+FC); every other trainable head
/// as [`AggregatorSpec::build`] fits it on ~`sample_size` locals of the training database
/// maps (100 from each sampled image: NetVLAD's and CRN's k-means, RRM's size).
pub fn initial_head(
    spec: &AggregatorSpec,
    fc_dim: Option<usize>,
    fc_init: FcInit,
    database: &MapCache,
) -> Result<Aggregator> {
    ensure!(!database.is_empty(), "no training database maps");
    Ok(match spec.kind {
        AggregatorKind::Gem => {
            let fc = fc_dim
                .map(|d| match fc_init {
                    FcInit::Identity => Linear::identity(database.channels(), d),
                    FcInit::Random => Linear::init(database.channels(), d, spec.seed),
                })
                .transpose()?;
            let Aggregator::Gem(gem) = spec.build(&[])? else {
                unreachable!("a GeM spec builds GeM")
            };
            Aggregator::Gem(Gem { fc, ..gem })
        }
        kind if AggregatorKind::TRAINABLE.contains(&kind) => {
            ensure!(
                fc_dim.is_none(),
                "--fc-dim is for GeM; {kind}'s descriptor has its own size"
            );
            let images = spec.sample_size.div_ceil(FEATURES_PER_IMAGE).max(1);
            let mut pick = crate::rng::Rng::new(spec.seed).sample_indices(database.len(), images);
            pick.sort_unstable();
            let maps: Vec<_> = pick.iter().map(|&i| database.get(i)).collect();
            spec.build(&maps)
                .context("fitting the initial head on the training database")?
        }
        other => {
            let names: Vec<&str> = AggregatorKind::TRAINABLE
                .iter()
                .map(|k| k.as_str())
                .collect();
            bail!(
                "--aggregator {other} has no parameters to train: use {}",
                names.join(", ")
            )
        }
    })
}
