//! MixVPR's head from its checkpoint (`aggregator.*`, the original module names:
//! `mix.{i}.mix.{0,1,3}`, `channel_proj`, `row_proj`), loaded strictly into
//! [`crate::aggregate::MixVpr`]: its sizes are read from the tensors, every parameter must be
//! there with its shape, and a tensor under `aggregator.` that MixVPR does not have is an
//! error naming it.

use anyhow::{bail, ensure, Context, Result};
use std::collections::BTreeSet;

use super::import_heads::{get, under, PREFIX};
use crate::aggregate::mixvpr::{MixVpr, MixVprShape};
use crate::aggregate::Aggregator;
use crate::model::pth::StateDict;
use crate::trainable::Layer;

/// MixVPR's head for `channels`-channel maps of `map` = (height, width).
pub fn mixvpr_head(sd: &StateDict, channels: usize, map: (usize, usize)) -> Result<Aggregator> {
    let cp = get(sd, PREFIX, "channel_proj.weight", 2)?;
    let rp = get(sd, PREFIX, "row_proj.weight", 2)?;
    let hw = map.0 * map.1;
    ensure!(
        cp.shape[1] == channels,
        "{PREFIX}channel_proj.weight has shape {:?}, but the backbone gives {channels} \
         channels (expected [{}, {channels}])",
        cp.shape,
        cp.shape[0]
    );
    ensure!(
        rp.shape[1] == hw,
        "{PREFIX}row_proj.weight has shape {:?}: made for maps of {} locations, but the \
         backbone gives {}×{} = {hw} at this input size (expected [{}, {hw}]; MixVPR's own is \
         320×320, 20×20 maps)",
        rp.shape,
        rp.shape[1],
        map.0,
        map.1,
        rp.shape[0]
    );
    let depth = (0..)
        .take_while(|i| sd.contains_key(&format!("{PREFIX}mix.{i}.mix.0.weight")))
        .count();
    ensure!(
        depth > 0,
        "the checkpoint has no {PREFIX}mix.0.mix.0.weight"
    );
    let hidden = get(sd, PREFIX, "mix.0.mix.1.weight", 2)?.shape[0];
    let shape = MixVprShape {
        out_channels: cp.shape[0],
        out_rows: rp.shape[0],
        depth,
        mlp_ratio: hidden as f32 / hw as f32,
    };
    let mut head = MixVpr::new(channels, map.0, map.1, shape, 0)?;
    // A tensor of a deeper mixer stack says how deep the file is; the other checks
    // (missing, mis-shaped) are `load_named`'s.
    let tensors = under(sd, PREFIX);
    let known: BTreeSet<String> = head.params().iter().map(|p| p.name.clone()).collect();
    if let Some((extra, ..)) = tensors.iter().find(|(n, ..)| !known.contains(n)) {
        bail!("{PREFIX}{extra} is not a tensor of MixVPR's head ({depth} mixers)");
    }
    head.load_named(&tensors)
        .with_context(|| format!("MixVPR's head under {PREFIX}"))?;
    Ok(Aggregator::Mixvpr(head))
}
