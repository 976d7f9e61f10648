//! The heads of BoQ, SALAD and MegaLoc from their checkpoints, under the original module
//! names (`aggregator.*`; MegaLoc's SALAD layers under `aggregator.agg.*` beside its final
//! `aggregator.linear`): the sizes are read from the tensors, the head is built at them and
//! loaded with [`Layer::load_named`], which refuses a missing, extra or mis-shaped tensor by
//! name.

use anyhow::{bail, ensure, Context, Result};

use crate::aggregate::{Aggregator, Boq, BoqShape, Salad, SaladShape};
use crate::model::pth::{StateDict, Tensor};
use crate::trainable::Layer;

/// The prefix of the heads in the methods' checkpoints.
pub const PREFIX: &str = "aggregator.";

/// Every tensor under `prefix`, named without it, as [`Layer::load_named`] takes them.
pub fn under(sd: &StateDict, prefix: &str) -> Vec<(String, Vec<usize>, Vec<f32>)> {
    sd.range(prefix.to_string()..)
        .take_while(|(k, _)| k.starts_with(prefix))
        .map(|(k, t)| {
            (
                k[prefix.len()..].to_string(),
                t.shape.clone(),
                t.data.clone(),
            )
        })
        .collect()
}

/// `prefix + name`, which must have `rank` dimensions.
pub(crate) fn get<'a>(
    sd: &'a StateDict,
    prefix: &str,
    name: &str,
    rank: usize,
) -> Result<&'a Tensor> {
    let key = format!("{prefix}{name}");
    match sd.get(&key) {
        Some(t) if t.shape.len() == rank => Ok(t),
        Some(t) => bail!("{key} has shape {:?}, expected {rank} dimensions", t.shape),
        None => bail!("the checkpoint has no {key}"),
    }
}

/// Checks that a head's first layer takes the backbone's `channels`.
fn check_channels(key: &str, t: &Tensor, channels: usize) -> Result<()> {
    ensure!(
        t.shape.get(1) == Some(&channels),
        "{key} has shape {:?}, but the backbone gives {channels} channels (expected [{}, \
         {channels}, …])",
        t.shape,
        t.shape[0]
    );
    Ok(())
}

/// BoQ's head (`src/boq.py`) for `channels`-channel maps: `proj_c` gives the projection's
/// width, `boqs.0.queries` the queries, the `boqs.N` present the layers, `fc` the rows;
/// attention heads are `proj_channels / 64` as the original fixes them.
pub fn boq_head(sd: &StateDict, channels: usize) -> Result<Aggregator> {
    let proj = get(sd, PREFIX, "proj_c.weight", 4)?;
    check_channels(&format!("{PREFIX}proj_c.weight"), proj, channels)?;
    let queries = get(sd, PREFIX, "boqs.0.queries", 3)?;
    let layers = (0..)
        .take_while(|i| sd.contains_key(&format!("{PREFIX}boqs.{i}.queries")))
        .count();
    let fc = get(sd, PREFIX, "fc.weight", 2)?;
    let shape = BoqShape {
        proj_channels: proj.shape[0],
        queries: queries.shape[1],
        layers,
        rows: fc.shape[0],
    };
    let mut head = Boq::new(channels, shape, 0)?;
    head.load_named(&under(sd, PREFIX))
        .with_context(|| format!("BoQ's head under {PREFIX}"))?;
    Ok(Aggregator::Boq(head))
}

/// SALAD's head (`models/aggregators/salad.py`) under `prefix` for `channels`-channel maps,
/// with MegaLoc's final Linear at `linear` (`aggregator.linear.*`) when given: clusters from
/// `score.3`, cluster features from `cluster_features.3`, the token's from
/// `token_features.2`, the hidden width from `score.0`.
pub fn salad_head(
    sd: &StateDict,
    prefix: &str,
    channels: usize,
    linear: Option<&str>,
) -> Result<Aggregator> {
    let first = get(sd, prefix, "score.0.weight", 4)?;
    check_channels(&format!("{prefix}score.0.weight"), first, channels)?;
    let out_dim = match linear {
        Some(l) => Some(get(sd, l, "weight", 2)?.shape[0]),
        None => None,
    };
    let shape = SaladShape {
        clusters: get(sd, prefix, "score.3.weight", 4)?.shape[0],
        cluster_dim: get(sd, prefix, "cluster_features.3.weight", 4)?.shape[0],
        token_dim: get(sd, prefix, "token_features.2.weight", 2)?.shape[0],
        hidden: first.shape[0],
        out_dim,
        ..SaladShape::default()
    };
    let mut head = Salad::new(channels, shape, 0)?;
    let mut tensors = under(sd, prefix);
    if let Some(l) = linear {
        tensors.extend(
            under(sd, l)
                .into_iter()
                .map(|(k, s, v)| (format!("linear.{k}"), s, v)),
        );
    }
    head.load_named(&tensors)
        .with_context(|| format!("SALAD's head under {prefix}"))?;
    Ok(Aggregator::Salad(head))
}
