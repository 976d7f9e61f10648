//! MixVPR's head from its checkpoint (`aggregator.*`, the original module names:
//! `mix.{i}.mix.{0,1,3}`, `channel_proj`, `row_proj`), loaded strictly into
//! [`crate::aggregate::MixVpr`]: its sizes are read from the tensors, every parameter must be
//! there with its shape, and a tensor under `aggregator.` that MixVPR does not have is an
//! error naming it.

use anyhow::{bail, ensure, Result};
use std::collections::BTreeSet;

use crate::aggregate::mixvpr::{MixVpr, MixVprShape};
use crate::aggregate::Aggregator;
use crate::model::pth::{StateDict, Tensor};
use crate::trainable::Layer;

/// The prefix of MixVPR's head in its checkpoint.
pub const PREFIX: &str = "aggregator.";

fn get<'a>(sd: &'a StateDict, name: &str) -> Result<&'a Tensor> {
    match sd.get(&format!("{PREFIX}{name}")) {
        Some(t) if t.shape.len() == 2 => Ok(t),
        Some(t) => bail!("{PREFIX}{name} has shape {:?}, expected a matrix", t.shape),
        None => bail!("the checkpoint has no {PREFIX}{name}"),
    }
}

/// MixVPR's head for `channels`-channel maps of `map` = (height, width).
pub fn mixvpr_head(sd: &StateDict, channels: usize, map: (usize, usize)) -> Result<Aggregator> {
    let (cp, rp) = (get(sd, "channel_proj.weight")?, get(sd, "row_proj.weight")?);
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
    let hidden = get(sd, "mix.0.mix.1.weight")?.shape[0];
    let shape = MixVprShape {
        out_channels: cp.shape[0],
        out_rows: rp.shape[0],
        depth,
        mlp_ratio: hidden as f32 / hw as f32,
    };
    let mut head = MixVpr::new(channels, map.0, map.1, shape, 0)?;
    let wanted: Vec<(String, Vec<usize>)> = head
        .params()
        .iter()
        .map(|p| (p.name.clone(), p.shape.clone()))
        .collect();
    let mut values = Vec::with_capacity(wanted.len());
    for (name, shape) in &wanted {
        let key = format!("{PREFIX}{name}");
        let Some(t) = sd.get(&key) else {
            bail!("the checkpoint has no {key} (MixVPR's, shape {shape:?})")
        };
        ensure!(
            &t.shape == shape,
            "{key} has shape {:?}, expected {shape:?}",
            t.shape
        );
        values.push(&t.data);
    }
    let known: BTreeSet<String> = wanted.iter().map(|(n, _)| format!("{PREFIX}{n}")).collect();
    if let Some(extra) = sd
        .keys()
        .find(|k| k.starts_with(PREFIX) && !known.contains(*k))
    {
        bail!(
            "{extra} is not a tensor of MixVPR's head ({} mixers)",
            depth
        );
    }
    for (slot, v) in head.params_mut().into_iter().zip(values) {
        slot.copy_from_slice(v);
    }
    Ok(Aggregator::Mixvpr(head))
}
