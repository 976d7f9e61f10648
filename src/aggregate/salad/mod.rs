//! SALAD (Izquierdo & Civera, CVPR 2024; `serizba/salad`, `models/aggregators/salad.py`):
//! per-location cluster features and cluster scores (1×1 convolution → ReLU → 1×1
//! convolution each), an optimal-transport assignment of the locations to the clusters with
//! a learned dust bin ([`sinkhorn`]), the assigned features summed per cluster and
//! L2-normalised over the cluster dimension, then concatenated with the global token's
//! features (Linear → ReLU → Linear, L2) and L2-normalised: `clusters·cluster_dim +
//! token_dim` dimensions. MegaLoc's head (`gmberton/MegaLoc`, `megaloc_model.py`,
//! `Aggregator`) is the same with a final Linear to `out_dim` and one more L2
//! ([`SaladShape::megaloc`]).
//!
//! The global token is DINOv2's class token in the original: the map's
//! [`FeatureMap::token`] when the backbone gives one (a DINOv2 built with the class token
//! as its second output, as `models import salad|megaloc` writes it), else the map's mean
//! over its locations (for a CNN the natural summary; also in training, whose cached maps
//! keep no token: `vgloc train` refuses SALAD on a backbone with the `cls` output, so that
//! a head is served on the global token it was trained on). Dropout (0.3 in
//! the original) acts after the first convolution of the cluster and score branches in
//! training steps only ([`crate::trainable::graph::Vars::dropout`]); the service's forward
//! is the model in eval mode.

pub mod sinkhorn;

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::cost::HeadCost;
use super::head::{self, Head};
use super::{l2_normalize, matmul_abt, AggregatorKind, Linear};
use crate::model::FeatureMap;
use crate::trainable::{Array, Layer, Param};

/// The sizes of a SALAD head.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SaladShape {
    /// Clusters m.
    pub clusters: usize,
    /// Cluster feature dimension l.
    pub cluster_dim: usize,
    /// Global token dimension g.
    pub token_dim: usize,
    /// Hidden width of the three MLPs (512 in the original).
    pub hidden: usize,
    /// A final Linear to this many dimensions, then L2 (MegaLoc's 8448); none in SALAD.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub out_dim: Option<usize>,
    /// Dropout in training after the branches' first convolution (0.3 in the original).
    #[serde(default = "default_dropout")]
    pub dropout: f32,
}

/// SALAD's training dropout.
fn default_dropout() -> f32 {
    0.3
}

impl Default for SaladShape {
    /// The paper's: 64 clusters of 128, token 256, hidden 512 (8448 dimensions).
    fn default() -> Self {
        SaladShape {
            clusters: 64,
            cluster_dim: 128,
            token_dim: 256,
            hidden: 512,
            out_dim: None,
            dropout: default_dropout(),
        }
    }
}

impl SaladShape {
    /// MegaLoc's: 64 clusters of 256, token 256, hidden 512, then Linear 16640 → 8448.
    pub fn megaloc() -> SaladShape {
        SaladShape {
            cluster_dim: 256,
            out_dim: Some(8448),
            ..SaladShape::default()
        }
    }
}

/// A SALAD head; the 1×1 convolutions are Linears over each location.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Salad {
    /// `token_features.0`, `.2`.
    pub token: [Linear; 2],
    /// `cluster_features.0`, `.3`.
    pub cluster: [Linear; 2],
    /// `score.0`, `.3`.
    pub score: [Linear; 2],
    /// The dust bin's score z.
    pub dust_bin: f32,
    /// MegaLoc's final `linear` (then L2); none in SALAD.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linear: Option<Box<Linear>>,
    /// Training dropout after the cluster and score branches' first convolution.
    #[serde(default)]
    pub dropout: f32,
}

/// Two 1×1 convolutions with a ReLU between.
fn mlp_per_location(layers: &[Linear; 2], x: &[f32], n: usize) -> Vec<f32> {
    let mut h = layers[0].apply_columns(x, n);
    h.iter_mut().for_each(|v| *v = v.max(0.0));
    layers[1].apply_columns(&h, n)
}

impl Salad {
    /// PyTorch's default initialisation for `channels`-channel maps, dust bin 1.
    pub fn new(channels: usize, shape: SaladShape, seed: u64) -> Result<Salad> {
        let SaladShape {
            clusters,
            cluster_dim,
            token_dim,
            hidden,
            out_dim,
            dropout,
        } = shape;
        ensure!(
            (0.0..1.0).contains(&dropout),
            "SALAD's dropout must be in [0, 1), got {dropout}"
        );
        let pair = |out: usize, s: u64| -> Result<[Linear; 2]> {
            Ok([
                Linear::init(channels, hidden, seed.wrapping_add(s))?,
                Linear::init(hidden, out, seed.wrapping_add(s + 1))?,
            ])
        };
        Ok(Salad {
            token: pair(token_dim, 0)?,
            cluster: pair(cluster_dim, 2)?,
            score: pair(clusters, 4)?,
            dust_bin: 1.0,
            linear: match out_dim {
                Some(d) => Some(Box::new(Linear::init(
                    clusters * cluster_dim + token_dim,
                    d,
                    seed + 6,
                )?)),
                None => None,
            },
            dropout,
        })
    }

    fn clusters(&self) -> usize {
        self.score[1].out_dim
    }

    fn cluster_dim(&self) -> usize {
        self.cluster[1].out_dim
    }
}

/// `name.0` and `name.{last}` of a pair of layers (`1×1` convolutions when `conv`).
fn pair_params<'a>(name: &str, last: usize, l: &'a [Linear; 2], conv: bool) -> Vec<Param<'a>> {
    let mut out = Vec::new();
    for (i, layer) in [(0, &l[0]), (last, &l[1])] {
        let shape: Vec<usize> = match conv {
            true => vec![layer.out_dim, layer.in_dim, 1, 1],
            false => vec![layer.out_dim, layer.in_dim],
        };
        out.push(Param::new(
            format!("{name}.{i}.weight"),
            &shape,
            &layer.weight,
        ));
        out.push(Param::new(
            format!("{name}.{i}.bias"),
            &[layer.out_dim],
            &layer.bias,
        ));
    }
    out
}

impl Layer for Salad {
    fn label(&self) -> String {
        let (m, l, g) = (self.clusters(), self.cluster_dim(), self.token[1].out_dim);
        match &self.linear {
            None => format!("salad({m}x{l}+{g})"),
            Some(fc) => format!("salad({m}x{l}+{g}→{})", fc.out_dim),
        }
    }

    fn params(&self) -> Vec<Param<'_>> {
        let mut out = pair_params("token_features", 2, &self.token, false);
        out.extend(pair_params("cluster_features", 3, &self.cluster, true));
        out.extend(pair_params("score", 3, &self.score, true));
        out.push(Param::new(
            "dust_bin",
            &[],
            std::slice::from_ref(&self.dust_bin),
        ));
        if let Some(fc) = &self.linear {
            let shape = [fc.out_dim, fc.in_dim];
            out.push(Param::new("linear.weight", &shape, &fc.weight));
            out.push(Param::new("linear.bias", &[fc.out_dim], &fc.bias));
        }
        out
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out: Vec<&mut [f32]> = Vec::new();
        for pair in [&mut self.token, &mut self.cluster, &mut self.score] {
            for l in pair.iter_mut() {
                out.push(&mut l.weight);
                out.push(&mut l.bias);
            }
        }
        out.push(std::slice::from_mut(&mut self.dust_bin));
        if let Some(fc) = &mut self.linear {
            out.extend([&mut fc.weight[..], &mut fc.bias]);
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
        use crate::trainable::graph::ops::l2_normalize;
        use candle_core::Tensor;
        let (b, c, h, w) = x.dims4()?;
        let n = h * w;
        let xs = x.reshape((b, c, n))?;
        let conv = |x: &Tensor, name: &str| vars.conv1x1(x, name);
        // nn.Sequential(conv, dropout, ReLU, conv): indices 0 and 3.
        let branch = |name: &str| -> Result<Tensor> {
            let h = vars.dropout(&conv(&xs, &format!("{name}.0"))?, self.dropout)?;
            conv(&h.relu()?, &format!("{name}.3"))
        };
        let (f, s) = (branch("cluster_features")?, branch("score")?);
        let lin = |x: &Tensor, name: &str| vars.linear(x, name);
        let t = lin(
            &lin(&xs.mean(2)?, "token_features.0")?.relu()?,
            "token_features.2",
        )?;
        let p = sinkhorn::matching_probs_graph(&s, vars.get("dust_bin")?)?;
        let agg = f.matmul(&p.transpose(1, 2)?)?; // B×l×m
        let (l, m) = (self.cluster_dim(), self.clusters());
        let agg = l2_normalize(&agg, 1)?.reshape((b, l * m))?;
        let out = l2_normalize(&Tensor::cat(&[&l2_normalize(&t, 1)?, &agg], 1)?, 1)?;
        match self.linear {
            None => Ok(out),
            Some(_) => Ok(l2_normalize(&lin(&out, "linear")?, 1)?),
        }
    }
}

impl Head for Salad {
    fn kind(&self) -> AggregatorKind {
        AggregatorKind::Salad
    }

    fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        let (c, n) = (map.channels, map.locations());
        for l in [&self.token[0], &self.cluster[0], &self.score[0]] {
            l.check(c)?;
        }
        let (m, l) = (self.clusters(), self.cluster_dim());
        ensure!(
            n > m,
            "SALAD needs more locations than clusters: the map has {n}, the head {m} clusters"
        );
        let f = mlp_per_location(&self.cluster, &map.data, n);
        let s = mlp_per_location(&self.score, &map.data, n);
        let p = sinkhorn::matching_probs(&s, m, n, self.dust_bin)?;
        // Per cluster the assigned features summed: f (l×n) · pᵀ (n×m), then each cluster's
        // column normalised over l; flattened l-major as torch's `flatten(1)`.
        let mut agg = matmul_abt(&f, l, n, &p, m);
        for k in 0..m {
            let norm = (0..l).map(|i| agg[i * m + k].powi(2)).sum::<f32>().sqrt();
            let inv = 1.0 / norm.max(super::NORM_EPS);
            (0..l).for_each(|i| agg[i * m + k] *= inv);
        }
        let global = match &map.token {
            Some(t) => t.clone(),
            None => (map.data.chunks_exact(n))
                .map(|plane| plane.iter().sum::<f32>() / n as f32)
                .collect(),
        };
        let mut hidden = self.token[0].apply(&global);
        hidden.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut t = self.token[1].apply(&hidden);
        l2_normalize(&mut t);
        t.extend(agg);
        l2_normalize(&mut t);
        if let Some(fc) = &self.linear {
            fc.check(t.len())?;
            t = fc.apply(&t);
            l2_normalize(&mut t);
        }
        Ok(t)
    }

    fn channels(&self) -> Option<usize> {
        Some(self.token[0].in_dim)
    }

    fn output_dim(&self, _channels: usize) -> usize {
        match &self.linear {
            Some(fc) => fc.out_dim,
            None => self.clusters() * self.cluster_dim() + self.token[1].out_dim,
        }
    }

    fn cost(&self, _channels: usize, height: usize, width: usize) -> HeadCost {
        let params: usize = self.params().iter().map(|p| p.values.len()).sum();
        let n = (height * width) as u64;
        let per_location: u64 = [&self.cluster, &self.score]
            .iter()
            .flat_map(|pair| pair.iter())
            .map(|l| l.weight.len() as u64)
            .sum();
        let token: u64 = (self.token.iter().chain(self.linear.as_deref()))
            .map(|l| l.weight.len() as u64)
            .sum();
        let assign = (self.cluster_dim() * self.clusters()) as u64 * n;
        HeadCost::new(params, n * per_location + token + assign)
    }
}

#[cfg(test)]
impl Salad {
    /// A small SALAD for the tests' maps (12 or 30 locations, 3 clusters), its dust bin
    /// away from 1 and its first layers' biases keeping the ReLUs' inputs positive (a
    /// finite difference across a ReLU's kink is not its derivative).
    pub(crate) fn example(channels: usize) -> Salad {
        let shape = SaladShape {
            clusters: 3,
            cluster_dim: 4,
            token_dim: 2,
            hidden: 6,
            out_dim: None,
            dropout: 0.3,
        };
        let mut s = Salad::new(channels, shape, 21).expect("a valid head");
        s.dust_bin = 0.7;
        for pair in [&mut s.token, &mut s.cluster, &mut s.score] {
            pair[0].bias.iter_mut().for_each(|b| *b += 3.0);
        }
        s
    }

    /// [`example`](Self::example) with MegaLoc's final Linear (to 5 dimensions).
    pub(crate) fn example_megaloc(channels: usize) -> Salad {
        let mut s = Salad::example(channels);
        s.linear = Some(Box::new(Linear::init(14, 5, 22).expect("a linear")));
        s
    }
}

#[cfg(all(test, feature = "train"))]
mod tests;

#[cfg(test)]
#[path = "token_tests.rs"]
mod token_tests;
