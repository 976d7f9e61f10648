//! GeM (generalised mean pooling), optionally followed by DVGB's trained FC layer: the
//! service's forward and the training graph of one trainable head.

use anyhow::Result;
use serde::{Deserialize, Serialize};

use super::pool_input;
use crate::aggregate::cost::HeadCost;
use crate::aggregate::head::{self, Head};
use crate::aggregate::{l2_normalize, AggregatorKind, L2Mode, Linear, NORM_EPS};
use crate::model::FeatureMap;
use crate::trainable::{Array, Layer, Param};

/// Clamp before the power in GeM, so that `x^p` is defined for non-positive `x`.
pub const GEM_EPS: f32 = 1e-6;

/// GeM with exponent `p`, then with `fc` DVGB's `Linear` + L2 (`after_pool` normalises the
/// pooled vector before the layer, as DVGB's `Sequential(GeM, L2Norm, Flatten, Linear,
/// L2Norm)`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Gem {
    /// The GeM exponent (3 in DVGB; trainable).
    pub p: f32,
    /// Normalisation around the pooling.
    pub l2: L2Mode,
    /// DVGB's `--fc_output_dim` layer (Linear + L2), when trained or imported with one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fc: Option<Linear>,
}

/// GeM without FC: per channel `(mean over locations of max(x, 1e-6)^p)^(1/p)`.
pub fn gem(map: &FeatureMap, p: f32, l2: L2Mode) -> Vec<f32> {
    divided_by_norm(&pooled(map, p, l2))
}

/// `v / max(‖v‖, 1e-12)`, dividing (not multiplying by the inverse, as `l2_normalize` does):
/// GeM's descriptors have always been rounded this way.
fn divided_by_norm(v: &[f32]) -> Vec<f32> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(NORM_EPS);
    v.iter().map(|x| x / norm).collect()
}

/// Per channel GeM of the map's values (locals normalised first for `before_pool`).
fn pooled(map: &FeatureMap, p: f32, l2: L2Mode) -> Vec<f32> {
    let x = pool_input(map, l2);
    let hw = map.locations();
    // powi is much cheaper than powf and the default p=3 is an integer.
    let int_p = (p.fract() == 0.0 && (1.0..=16.0).contains(&p)).then_some(p as i32);
    x.chunks_exact(hw)
        .map(|plane| {
            let sum: f64 = plane
                .iter()
                .map(|&v| {
                    let v = v.max(GEM_EPS);
                    f64::from(int_p.map_or_else(|| v.powf(p), |i| v.powi(i)))
                })
                .sum();
            ((sum / hw as f64) as f32).powf(1.0 / p)
        })
        .collect()
}

impl Layer for Gem {
    fn label(&self) -> String {
        let (p, l2) = (self.p, self.l2);
        match &self.fc {
            None => format!("gem(p={p},l2={l2})"),
            Some(fc) => format!("gem(p={p},l2={l2},fc={})", fc.out_dim),
        }
    }

    fn params(&self) -> Vec<Param<'_>> {
        let mut out = vec![Param::new("p", &[1], std::slice::from_ref(&self.p))];
        if let Some(fc) = &self.fc {
            out.push(Param::new(
                "fc.weight",
                &[fc.out_dim, fc.in_dim],
                &fc.weight,
            ));
            out.push(Param::new("fc.bias", &[fc.out_dim], &fc.bias));
        }
        out
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out: Vec<&mut [f32]> = vec![std::slice::from_mut(&mut self.p)];
        if let Some(fc) = &mut self.fc {
            out.push(&mut fc.weight);
            out.push(&mut fc.bias);
        }
        out
    }

    fn forward_batch(&self, x: &Array) -> Result<Array> {
        head::forward_batch(self, x)
    }

    #[cfg(feature = "train")]
    fn graph(
        &self,
        vars: &crate::trainable::graph::Vars,
        x: &candle_core::Tensor,
    ) -> Result<candle_core::Tensor> {
        use crate::trainable::graph::ops::{l2_normalize, linear};
        let (b, c, h, w) = x.dims4()?;
        let pooled = gem_graph(&x.reshape((b, c, h * w))?, vars.get("p")?, self.l2)?;
        let pre = match self.fc {
            Some(_) => {
                let input = match self.l2 {
                    L2Mode::AfterPool => l2_normalize(&pooled, 1)?,
                    _ => pooled,
                };
                linear(&input, vars.get("fc.weight")?, Some(vars.get("fc.bias")?))?
            }
            None => pooled,
        };
        Ok(l2_normalize(&pre, 1)?)
    }
}

/// GeM over the locals (B×C×L) with the one-element exponent `p`: B×C.
#[cfg(feature = "train")]
pub fn gem_graph(
    locals: &candle_core::Tensor,
    p: &candle_core::Tensor,
    l2: L2Mode,
) -> Result<candle_core::Tensor> {
    use crate::trainable::graph::ops::{l2_normalize, pow};
    let x = match l2 {
        L2Mode::BeforePool => l2_normalize(locals, 1)?,
        _ => locals.clone(),
    };
    let x = x.clamp(GEM_EPS, f32::INFINITY)?;
    let mean = pow(&x, p)?.mean_keepdim(2)?.squeeze(2)?;
    Ok(mean.log()?.broadcast_div(p)?.exp()?)
}

impl Head for Gem {
    fn kind(&self) -> AggregatorKind {
        AggregatorKind::Gem
    }

    fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        let Some(fc) = &self.fc else {
            return Ok(gem(map, self.p, self.l2));
        };
        fc.check(map.channels)?;
        let mut q = pooled(map, self.p, self.l2);
        if self.l2 == L2Mode::AfterPool {
            l2_normalize(&mut q);
        }
        Ok(divided_by_norm(&fc.apply(&q)))
    }

    fn channels(&self) -> Option<usize> {
        self.fc.as_ref().map(|fc| fc.in_dim)
    }

    fn output_dim(&self, channels: usize) -> usize {
        self.fc.as_ref().map_or(channels, |fc| fc.out_dim)
    }

    fn cost(&self, _channels: usize, _height: usize, _width: usize) -> HeadCost {
        match &self.fc {
            Some(fc) => HeadCost::new(
                1 + fc.weight.len() + fc.bias.len(),
                (fc.in_dim * fc.out_dim) as u64,
            ),
            None => HeadCost::new(1, 0),
        }
    }
}

#[cfg(test)]
impl Gem {
    /// GeM under every normalisation, with and without an FC layer, on `channels` maps.
    pub(crate) fn examples(channels: usize) -> Vec<Gem> {
        let mut out = Vec::new();
        for &l2 in L2Mode::ALL {
            out.push(Gem {
                p: 2.5,
                l2,
                fc: None,
            });
            let fc = Linear::init(channels, 4, 3).expect("a valid layer");
            out.push(Gem {
                p: 3.0,
                l2,
                fc: Some(fc),
            });
        }
        out
    }
}
