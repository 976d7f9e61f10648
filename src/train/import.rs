//! Heads trained in PyTorch: the `aggregation.*` parameters of a deep-visual-geo-localization
//! benchmark checkpoint (next to the backbone `models build --weights` reads) as a head file.
//!
//! DVGB's module layout gives the keys: NetVLAD is `aggregation.{centroids, conv.weight}`;
//! GeM is `aggregation.N.p` inside `Sequential(L2Norm, GeM, Flatten)` (`before_pool`, N = 1)
//! or `Sequential(GeM, L2Norm, Flatten)` (`after_pool`, N = 0); `--fc_output_dim` wraps that
//! as `aggregation.0.N.p` with the layer at `aggregation.1.{weight, bias}`. A `module.`
//! (DataParallel) or `model_state_dict.` prefix is allowed.

use anyhow::{bail, ensure, Result};

use crate::aggregate::{Aggregator, L2Mode, Linear, NetVlad};
use crate::model::pth::{StateDict, Tensor};

/// The head of a DVGB checkpoint, or `None` when it has no `aggregation.*` parameters.
pub fn head_from_state_dict(sd: &StateDict) -> Result<Option<Aggregator>> {
    let Some(prefix) = sd.keys().find_map(|k| {
        k.find("aggregation.")
            .map(|i| k[..i + "aggregation.".len()].to_string())
    }) else {
        return Ok(None);
    };
    let get = |k: &str| sd.get(&format!("{prefix}{k}"));
    if let (Some(c), Some(w)) = (get("centroids"), get("conv.weight")) {
        return netvlad(c, w).map(Some);
    }
    for (key, l2, fc) in [
        ("1.p", L2Mode::BeforePool, false),
        ("0.p", L2Mode::AfterPool, false),
        ("0.1.p", L2Mode::BeforePool, true),
        ("0.0.p", L2Mode::AfterPool, true),
    ] {
        let Some(p) = get(key) else { continue };
        ensure!(
            p.data.len() == 1,
            "{prefix}{key} has {} values, expected GeM's single p",
            p.data.len()
        );
        let fc = if fc {
            let (Some(w), Some(b)) = (get("1.weight"), get("1.bias")) else {
                bail!(
                    "{prefix}{key} is GeM inside an FC head, but {prefix}1.weight/bias are missing"
                )
            };
            ensure!(
                w.shape.len() == 2 && b.shape == [w.shape[0]],
                "{prefix}1.weight has shape {:?} and bias {:?}: not a Linear layer",
                w.shape,
                b.shape
            );
            Some(Linear {
                in_dim: w.shape[1],
                out_dim: w.shape[0],
                weight: w.data.clone(),
                bias: b.data.clone(),
            })
        } else {
            None
        };
        return Ok(Some(Aggregator::Gem {
            p: p.data[0],
            l2,
            fc,
        }));
    }
    let keys: Vec<&String> = sd.keys().filter(|k| k.starts_with(&prefix)).collect();
    bail!(
        "the checkpoint's aggregation parameters {keys:?} are neither DVGB's NetVLAD nor GeM (+FC)"
    )
}

fn netvlad(c: &Tensor, w: &Tensor) -> Result<Aggregator> {
    ensure!(
        c.shape.len() == 2,
        "aggregation.centroids has shape {:?}, expected K×C",
        c.shape
    );
    let (k, ch) = (c.shape[0], c.shape[1]);
    ensure!(
        w.data.len() == k * ch && (w.shape == [k, ch, 1, 1] || w.shape == [k, ch]),
        "aggregation.conv.weight has shape {:?}, expected {k}×{ch}×1×1 to match the centroids",
        w.shape
    );
    // α is not a parameter in DVGB; the initial weights are α·ĉ, so ‖w_k‖ recovers it.
    let alpha = w
        .data
        .chunks_exact(ch)
        .map(|r| r.iter().map(|v| v * v).sum::<f32>().sqrt())
        .sum::<f32>()
        / k as f32;
    Ok(Aggregator::Netvlad(NetVlad {
        clusters: k,
        channels: ch,
        centroids: c.data.clone(),
        alpha,
        assignment: w.data.clone(),
    }))
}
