//! RRM, the residual retrieval module of the deep visual geo-localization benchmark (after
//! Kordopatis-Zilos et al. 2021): global average pooling, LayerNorm, a residual two-layer
//! MLP (`fc2(relu(fc1(x))) + x`), LayerNorm, L2.

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::cost::HeadCost;
use super::fc::Linear;
use super::head::{self, Head};
use super::{l2_normalize, AggregatorKind};
use crate::model::FeatureMap;
use crate::trainable::{Array, Layer, Param};

pub use crate::trainable::LAYER_NORM_EPS;

/// A LayerNorm over a vector: `γ (x − mean) / sqrt(var + ε) + β`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerNorm {
    /// γ.
    pub weight: Vec<f32>,
    /// β.
    pub bias: Vec<f32>,
}

impl LayerNorm {
    /// γ = 1, β = 0 (PyTorch's initialisation).
    pub fn identity(dim: usize) -> LayerNorm {
        LayerNorm {
            weight: vec![1.0; dim],
            bias: vec![0.0; dim],
        }
    }

    /// Normalises `x` in place.
    pub fn apply(&self, x: &mut [f32]) {
        let n = x.len() as f32;
        let mean = x.iter().sum::<f32>() / n;
        let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
        let inv = 1.0 / (var + LAYER_NORM_EPS).sqrt();
        for ((v, g), b) in x.iter_mut().zip(&self.weight).zip(&self.bias) {
            *v = (*v - mean) * inv * g + b;
        }
    }
}

/// An RRM layer over C channels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rrm {
    /// The LayerNorm after pooling.
    pub ln1: LayerNorm,
    /// C → C.
    pub fc1: Linear,
    /// C → C.
    pub fc2: Linear,
    /// The LayerNorm after the residual sum.
    pub ln2: LayerNorm,
}

impl Rrm {
    /// PyTorch's initialisation for `channels`, the linear layers drawn from `seed`.
    pub fn new(channels: usize, seed: u64) -> Result<Rrm> {
        Ok(Rrm {
            ln1: LayerNorm::identity(channels),
            fc1: Linear::init(channels, channels, seed)?,
            fc2: Linear::init(channels, channels, seed.wrapping_add(1))?,
            ln2: LayerNorm::identity(channels),
        })
    }

    /// The channels it takes (and its descriptor's length).
    pub fn channels(&self) -> usize {
        self.fc1.in_dim
    }

    /// Every parameter (PyTorch's `parameters()` count): `2C² + 6C`.
    pub fn parameter_count(&self) -> usize {
        let ln = |l: &LayerNorm| l.weight.len() + l.bias.len();
        let fc = |f: &Linear| f.weight.len() + f.bias.len();
        ln(&self.ln1) + fc(&self.fc1) + fc(&self.fc2) + ln(&self.ln2)
    }

    /// Checks the layers' sizes against `channels`.
    pub fn check(&self, channels: usize) -> Result<()> {
        let c = self.channels();
        self.fc1.check(channels)?;
        self.fc2.check(c)?;
        ensure!(
            self.fc1.out_dim == c && self.fc2.out_dim == c,
            "RRM's layers must map {c} channels to {c}"
        );
        for ln in [&self.ln1, &self.ln2] {
            ensure!(
                ln.weight.len() == c && ln.bias.len() == c,
                "RRM's LayerNorm has {} weights for {c} channels",
                ln.weight.len()
            );
        }
        Ok(())
    }

    /// The L2-normalised C-dim descriptor of `map`.
    pub fn forward(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        self.check(map.channels)?;
        let hw = map.locations() as f32;
        let mut x: Vec<f32> = map
            .data
            .chunks_exact(map.locations())
            .map(|plane| plane.iter().sum::<f32>() / hw)
            .collect();
        self.ln1.apply(&mut x);
        let mut hidden = self.fc1.apply(&x);
        hidden.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut out = self.fc2.apply(&hidden);
        out.iter_mut().zip(&x).for_each(|(o, i)| *o += i);
        self.ln2.apply(&mut out);
        l2_normalize(&mut out);
        Ok(out)
    }
}

impl Layer for Rrm {
    fn label(&self) -> String {
        "rrm".into()
    }

    fn params(&self) -> Vec<Param<'_>> {
        let c = self.channels();
        vec![
            Param::new("ln1.weight", &[c], &self.ln1.weight),
            Param::new("ln1.bias", &[c], &self.ln1.bias),
            Param::new("fc1.weight", &[c, c], &self.fc1.weight),
            Param::new("fc1.bias", &[c], &self.fc1.bias),
            Param::new("fc2.weight", &[c, c], &self.fc2.weight),
            Param::new("fc2.bias", &[c], &self.fc2.bias),
            Param::new("ln2.weight", &[c], &self.ln2.weight),
            Param::new("ln2.bias", &[c], &self.ln2.bias),
        ]
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        vec![
            &mut self.ln1.weight,
            &mut self.ln1.bias,
            &mut self.fc1.weight,
            &mut self.fc1.bias,
            &mut self.fc2.weight,
            &mut self.fc2.bias,
            &mut self.ln2.weight,
            &mut self.ln2.bias,
        ]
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
        use crate::trainable::graph::ops::l2_normalize;
        let (b, c, h, w) = x.dims4()?;
        let pooled = x.reshape((b, c, h * w))?.mean(2)?;
        let x = vars.layer_norm(&pooled, "ln1")?;
        let hidden = vars.linear(&x, "fc1")?.relu()?;
        let out = (vars.linear(&hidden, "fc2")? + x)?;
        let out = vars.layer_norm(&out, "ln2")?;
        Ok(l2_normalize(&out, 1)?)
    }
}

impl Head for Rrm {
    fn kind(&self) -> AggregatorKind {
        AggregatorKind::Rrm
    }

    fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        self.forward(map)
    }

    fn channels(&self) -> Option<usize> {
        Some(Rrm::channels(self))
    }

    fn output_dim(&self, _channels: usize) -> usize {
        Rrm::channels(self)
    }

    fn cost(&self, _channels: usize, _height: usize, _width: usize) -> HeadCost {
        let c = Rrm::channels(self) as u64;
        HeadCost::new(self.parameter_count(), 2 * c * c)
    }
}

#[cfg(test)]
impl Rrm {
    /// An RRM whose norms are not the identity.
    pub(crate) fn example(channels: usize) -> Rrm {
        let mut r = Rrm::new(channels, 6).expect("a valid size");
        r.ln1.weight[0] = 1.3;
        r.ln2.bias[1] = -0.2;
        r
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_parameter_count_is_the_benchmarks_and_layer_norm_by_hand() {
        let rrm = Rrm::new(6, 1).unwrap();
        assert_eq!(rrm.parameter_count(), 2 * 36 + 6 * 6);
        let mut x = [1.0f32, 3.0];
        LayerNorm::identity(2).apply(&mut x);
        let s = 1.0 / (1.0f32 + LAYER_NORM_EPS).sqrt();
        assert!((x[0] + s).abs() < 1e-6 && (x[1] - s).abs() < 1e-6, "{x:?}");
    }
}
