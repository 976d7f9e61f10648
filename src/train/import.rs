//! Heads trained in PyTorch: the `aggregation.*` parameters of a deep-visual-geo-localization
//! benchmark checkpoint (next to the backbone `models build --weights` reads) as a head file.
//!
//! DVGB's module layout gives the keys: NetVLAD is `aggregation.{centroids, conv.weight}`,
//! CRN adds `aggregation.crn.{filter_3_3, filter_5_5, filter_7_7, acc_w}.{weight, bias}`,
//! RRM is `aggregation.{ln1, fc1, fc2, ln2}.{weight, bias}`;
//! GeM is `aggregation.N.p` inside `Sequential(L2Norm, GeM, Flatten)` (`before_pool`, N = 1)
//! or `Sequential(GeM, L2Norm, Flatten)` (`after_pool`, N = 0); `--fc_output_dim` wraps that
//! as `aggregation.0.N.p` with the layer at `aggregation.1.{weight, bias}`. CosPlace's and
//! EigenPlaces' GeM-FC is `Sequential(L2Norm, GeM, Flatten, Linear, L2Norm)`: `aggregation.1.p`
//! with the layer at `aggregation.3.{weight, bias}`. A `module.` (DataParallel) or
//! `model_state_dict.` prefix is allowed.

use anyhow::{bail, ensure, Result};

use crate::aggregate::crn::Conv;
use crate::aggregate::rrm::LayerNorm;
use crate::aggregate::{Aggregator, Crn, Gem, L2Mode, Linear, NetVlad, Rrm};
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
        let Aggregator::Netvlad(vlad) = netvlad(c, w)? else {
            unreachable!("netvlad() builds NetVLAD")
        };
        if get("crn.filter_3_3.weight").is_none() {
            return Ok(Some(Aggregator::Netvlad(vlad)));
        }
        return crn(vlad, &get).map(Some);
    }
    if get("ln1.weight").is_some() {
        return rrm(&get).map(Some);
    }
    // (p, normalisation, the FC layer's index: DVGB's `1`, CosPlace's `3`).
    let cosplace = get("3.weight").is_some() || get("3.bias").is_some();
    for (key, l2, fc) in [
        ("1.p", L2Mode::BeforePool, cosplace.then_some("3")),
        ("0.p", L2Mode::AfterPool, None),
        ("0.1.p", L2Mode::BeforePool, Some("1")),
        ("0.0.p", L2Mode::AfterPool, Some("1")),
    ] {
        let Some(p) = get(key) else { continue };
        ensure!(
            p.data.len() == 1,
            "{prefix}{key} has {} values, expected GeM's single p",
            p.data.len()
        );
        let fc = match fc {
            Some(at) => {
                let (w, b) = (get(&format!("{at}.weight")), get(&format!("{at}.bias")));
                let (Some(w), Some(b)) = (w, b) else {
                    bail!(
                        "{prefix}{key} is GeM inside an FC head, but {prefix}{at}.weight/bias \
                         are missing"
                    )
                };
                Some(linear(&format!("{prefix}{at}"), w, b)?)
            }
            None => None,
        };
        return Ok(Some(Aggregator::Gem(Gem {
            p: p.data[0],
            l2,
            fc,
        })));
    }
    let keys: Vec<&String> = sd.keys().filter(|k| k.starts_with(&prefix)).collect();
    bail!(
        "the checkpoint's aggregation parameters {keys:?} are none of DVGB's NetVLAD, CRN, RRM or GeM (+FC)"
    )
}

/// DVGB's `CRN`: NetVLAD's keys plus `crn.filter_{3_3,5_5,7_7}` and `crn.acc_w`.
fn crn<'a>(vlad: NetVlad, get: &dyn Fn(&str) -> Option<&'a Tensor>) -> Result<Aggregator> {
    let conv = |name: &str| -> Result<Conv> {
        let (Some(w), Some(b)) = (get(&format!("{name}.weight")), get(&format!("{name}.bias")))
        else {
            bail!("the CRN checkpoint lacks aggregation.{name}.weight/bias")
        };
        ensure!(
            w.shape.len() == 4 && w.shape[2] == w.shape[3] && b.shape == [w.shape[0]],
            "aggregation.{name}.weight has shape {:?} and bias {:?}: not a square convolution",
            w.shape,
            b.shape
        );
        Ok(Conv {
            in_channels: w.shape[1],
            out_channels: w.shape[0],
            kernel: w.shape[2],
            weight: w.data.clone(),
            bias: b.data.clone(),
        })
    };
    let crn = Crn {
        filters: ["crn.filter_3_3", "crn.filter_5_5", "crn.filter_7_7"]
            .iter()
            .map(|n| conv(n))
            .collect::<Result<_>>()?,
        fusion: conv("crn.acc_w")?,
        vlad,
    };
    crn.check()?;
    Ok(Aggregator::Crn(crn))
}

/// DVGB's `RRM`: `ln1`, `fc1`, `fc2`, `ln2`, each with weight and bias.
fn rrm<'a>(get: &dyn Fn(&str) -> Option<&'a Tensor>) -> Result<Aggregator> {
    let pair = |name: &str| -> Result<(&'a Tensor, &'a Tensor)> {
        match (get(&format!("{name}.weight")), get(&format!("{name}.bias"))) {
            (Some(w), Some(b)) => Ok((w, b)),
            _ => bail!("the RRM checkpoint lacks aggregation.{name}.weight/bias"),
        }
    };
    let norm = |name: &str| -> Result<LayerNorm> {
        let (w, b) = pair(name)?;
        Ok(LayerNorm {
            weight: w.data.clone(),
            bias: b.data.clone(),
        })
    };
    let fc = |name: &str| -> Result<Linear> {
        let (w, b) = pair(name)?;
        linear(&format!("aggregation.{name}"), w, b)
    };
    let rrm = Rrm {
        ln1: norm("ln1")?,
        fc1: fc("fc1")?,
        fc2: fc("fc2")?,
        ln2: norm("ln2")?,
    };
    rrm.check(rrm.channels())?;
    Ok(Aggregator::Rrm(rrm))
}

/// An `nn.Linear` from its `name.weight` (out×in) and `name.bias` (out).
fn linear(name: &str, w: &Tensor, b: &Tensor) -> Result<Linear> {
    ensure!(
        w.shape.len() == 2 && b.shape == [w.shape[0]],
        "{name}.weight has shape {:?} and bias {:?}: not a Linear layer",
        w.shape,
        b.shape
    );
    Ok(Linear {
        in_dim: w.shape[1],
        out_dim: w.shape[0],
        weight: w.data.clone(),
        bias: b.data.clone(),
    })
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

#[cfg(test)]
mod tests {
    use super::*;

    fn t(shape: &[usize]) -> Tensor {
        let n = shape.iter().product();
        Tensor::new(shape.to_vec(), (0..n).map(|i| i as f32 * 0.01).collect())
    }

    #[test]
    fn cosplace_gem_fc_keeps_its_linear_layer() {
        // CosPlace / EigenPlaces: Sequential(L2Norm, GeM, Flatten, Linear, L2Norm). The
        // Linear at aggregation.3 was dropped: the head read as plain GeM.
        let sd: StateDict = [
            ("backbone.0.weight", t(&[4, 3, 7, 7])),
            ("aggregation.1.p", Tensor::new(vec![1], vec![3.5])),
            ("aggregation.3.weight", t(&[5, 8])),
            ("aggregation.3.bias", t(&[5])),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        let Some(Aggregator::Gem(g)) = head_from_state_dict(&sd).unwrap() else {
            panic!("not GeM")
        };
        assert_eq!((g.p, g.l2), (3.5, L2Mode::BeforePool));
        let fc = g.fc.expect("the FC layer");
        assert_eq!((fc.out_dim, fc.in_dim), (5, 8));
        assert_eq!(fc.bias, t(&[5]).data);
        // Without its bias the layer is an error naming the keys, not a plain GeM.
        let mut no_bias = sd.clone();
        no_bias.remove("aggregation.3.bias");
        let e = head_from_state_dict(&no_bias).unwrap_err().to_string();
        assert!(e.contains("aggregation.3.weight/bias are missing"), "{e}");
        // DVGB's plain GeM (aggregation.1.p alone) stays plain.
        let plain: StateDict = sd.into_iter().filter(|(k, _)| !k.contains(".3.")).collect();
        let Some(Aggregator::Gem(g)) = head_from_state_dict(&plain).unwrap() else {
            panic!("not GeM")
        };
        assert!(g.fc.is_none());
    }
}
