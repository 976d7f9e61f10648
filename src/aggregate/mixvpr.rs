//! MixVPR (Ali-bey et al., WACV 2023; `amaralibey/MixVPR`, `models/aggregators/mixvpr.py`):
//! the map flattened to C rows of H·W values, `depth` feature mixers over each row
//! (`x + Linear(ReLU(Linear(LayerNorm(x))))`), a channel projection C → `out`, a row
//! projection H·W → `rows`, flattened and L2-normalised (`out·rows` dimensions). Its weights
//! are laid out per location, so it takes maps of exactly the H×W it was built for.

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::cost::HeadCost;
use super::head::{self, Head};
use super::rrm::LayerNorm;
use super::{l2_normalize, AggregatorKind, Linear};
use crate::model::FeatureMap;
use crate::rng::Rng;
use crate::trainable::{Array, Layer, Param};

/// One feature mixer over rows of H·W values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Mixer {
    /// `mix.0`.
    pub norm: LayerNorm,
    /// `mix.1`: H·W → H·W·ratio.
    pub fc1: Linear,
    /// `mix.3`: back to H·W.
    pub fc2: Linear,
}

/// A MixVPR head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MixVpr {
    /// The map height it was built for.
    pub in_h: usize,
    /// The map width it was built for.
    pub in_w: usize,
    /// The mixers, in order (`mix.{i}`).
    pub mix: Vec<Mixer>,
    /// C → out.
    pub channel_proj: Linear,
    /// H·W → rows.
    pub row_proj: Linear,
}

/// The sizes of a new MixVPR.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MixVprShape {
    /// Channel projection size (`out_channels`).
    pub out_channels: usize,
    /// Row projection size (`out_rows`).
    pub out_rows: usize,
    /// Mixers (`mix_depth`).
    pub depth: usize,
    /// The mixers' hidden size over H·W (`mlp_ratio`).
    pub mlp_ratio: f32,
}

impl Default for MixVprShape {
    /// The paper's 4096-dimensional model: 1024 × 4, 4 mixers, ratio 1.
    fn default() -> Self {
        MixVprShape {
            out_channels: 1024,
            out_rows: 4,
            depth: 4,
            mlp_ratio: 1.0,
        }
    }
}

/// `name.weight` and `name.bias` of `l`, as `nn.Linear` names them.
fn linear_params(name: String, l: &Linear) -> [Param<'_>; 2] {
    [
        Param::new(format!("{name}.weight"), &[l.out_dim, l.in_dim], &l.weight),
        Param::new(format!("{name}.bias"), &[l.out_dim], &l.bias),
    ]
}

/// `x · wᵀ + b` for `rows` rows of `x` (row-major) through `l`.
fn rows_through(l: &Linear, x: &[f32], rows: usize) -> Vec<f32> {
    l.apply_rows(x, rows)
}

impl MixVpr {
    /// MixVPR's initialisation for `channels`×`in_h`×`in_w` maps: the mixers' Linears
    /// normal(0, 0.02) (its `trunc_normal_`, whose ±2 bounds a 0.02 draw never reaches) with
    /// zero biases, LayerNorms at identity, the projections as PyTorch's `nn.Linear`.
    pub fn new(
        channels: usize,
        in_h: usize,
        in_w: usize,
        shape: MixVprShape,
        seed: u64,
    ) -> Result<MixVpr> {
        let hw = in_h * in_w;
        let hidden = (hw as f32 * shape.mlp_ratio) as usize;
        ensure!(
            hw >= 1 && hidden >= 1 && shape.depth >= 1,
            "MixVPR needs a map, a hidden size and at least one mixer (got {in_h}×{in_w}, \
             ratio {}, depth {})",
            shape.mlp_ratio,
            shape.depth
        );
        let mut rng = Rng::new(seed);
        let mut small = |i: usize, o: usize| -> Result<Linear> {
            let mut l = Linear::init(i, o, 0)?;
            l.weight.iter_mut().for_each(|w| *w = 0.02 * rng.normal());
            l.bias.iter_mut().for_each(|b| *b = 0.0);
            Ok(l)
        };
        let mix = (0..shape.depth)
            .map(|_| {
                Ok(Mixer {
                    norm: LayerNorm::identity(hw),
                    fc1: small(hw, hidden)?,
                    fc2: small(hidden, hw)?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(MixVpr {
            in_h,
            in_w,
            mix,
            channel_proj: Linear::init(channels, shape.out_channels, seed.wrapping_add(1))?,
            row_proj: Linear::init(hw, shape.out_rows, seed.wrapping_add(2))?,
        })
    }

    /// Refuses a map of another size than the weights' or of other channels.
    fn check(&self, map: &FeatureMap) -> Result<()> {
        ensure!(
            (map.height, map.width) == (self.in_h, self.in_w),
            "MixVPR's weights are for {}×{} maps, this map is {}×{} (the database and the \
             queries must be extracted at the size it was trained at)",
            self.in_h,
            self.in_w,
            map.height,
            map.width
        );
        self.channel_proj.check(map.channels)
    }
}

impl Layer for MixVpr {
    fn label(&self) -> String {
        let (o, r) = (self.channel_proj.out_dim, self.row_proj.out_dim);
        format!(
            "mixvpr({o}x{r},depth={},{}x{})",
            self.mix.len(),
            self.in_h,
            self.in_w
        )
    }

    fn params(&self) -> Vec<Param<'_>> {
        let hw = self.in_h * self.in_w;
        let mut out = Vec::new();
        for (i, m) in self.mix.iter().enumerate() {
            out.push(Param::new(
                format!("mix.{i}.mix.0.weight"),
                &[hw],
                &m.norm.weight,
            ));
            out.push(Param::new(
                format!("mix.{i}.mix.0.bias"),
                &[hw],
                &m.norm.bias,
            ));
            out.extend(linear_params(format!("mix.{i}.mix.1"), &m.fc1));
            out.extend(linear_params(format!("mix.{i}.mix.3"), &m.fc2));
        }
        out.extend(linear_params("channel_proj".into(), &self.channel_proj));
        out.extend(linear_params("row_proj".into(), &self.row_proj));
        out
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out: Vec<&mut [f32]> = Vec::new();
        for m in &mut self.mix {
            out.push(&mut m.norm.weight);
            out.push(&mut m.norm.bias);
            for l in [&mut m.fc1, &mut m.fc2] {
                out.push(&mut l.weight);
                out.push(&mut l.bias);
            }
        }
        for l in [&mut self.channel_proj, &mut self.row_proj] {
            out.push(&mut l.weight);
            out.push(&mut l.bias);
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
        let linear = |x: &candle_core::Tensor, name: &str| vars.linear(x, name);
        let (b, c, h, w) = x.dims4()?;
        ensure!(
            (h, w) == (self.in_h, self.in_w),
            "MixVPR's weights are for {}×{} maps, these are {h}×{w}",
            self.in_h,
            self.in_w
        );
        let mut t = x.reshape((b, c, h * w))?;
        for i in 0..self.mix.len() {
            let n = vars.layer_norm(&t, &format!("mix.{i}.mix.0"))?;
            let hidden = linear(&n, &format!("mix.{i}.mix.1"))?.relu()?;
            t = (t + linear(&hidden, &format!("mix.{i}.mix.3"))?)?;
        }
        let y = linear(&t.transpose(1, 2)?.contiguous()?, "channel_proj")?;
        let z = linear(&y.transpose(1, 2)?.contiguous()?, "row_proj")?;
        let (out, rows) = (self.channel_proj.out_dim, self.row_proj.out_dim);
        Ok(l2_normalize(&z.reshape((b, out * rows))?, 1)?)
    }
}

impl Head for MixVpr {
    fn kind(&self) -> AggregatorKind {
        AggregatorKind::Mixvpr
    }

    fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        self.check(map)?;
        let (c, hw) = (map.channels, self.in_h * self.in_w);
        let mut x = map.data.clone();
        for m in &self.mix {
            let mut n = x.clone();
            n.chunks_exact_mut(hw).for_each(|row| m.norm.apply(row));
            let mut hidden = rows_through(&m.fc1, &n, c);
            hidden.iter_mut().for_each(|v| *v = v.max(0.0));
            let y = rows_through(&m.fc2, &hidden, c);
            x.iter_mut().zip(&y).for_each(|(a, b)| *a += b);
        }
        // Channel projection: out×C · C×HW, each output row plus its bias.
        let cp = &self.channel_proj;
        let y = cp.apply_columns(&x, hw);
        let mut out = rows_through(&self.row_proj, &y, cp.out_dim);
        l2_normalize(&mut out);
        Ok(out)
    }

    fn channels(&self) -> Option<usize> {
        Some(self.channel_proj.in_dim)
    }

    fn output_dim(&self, _channels: usize) -> usize {
        self.channel_proj.out_dim * self.row_proj.out_dim
    }

    fn cost(&self, channels: usize, _height: usize, _width: usize) -> HeadCost {
        let params: usize = self.params().iter().map(|p| p.values.len()).sum();
        let hw = (self.in_h * self.in_w) as u64;
        let mixers: u64 = (self.mix.iter())
            .map(|m| channels as u64 * (m.fc1.weight.len() + m.fc2.weight.len()) as u64)
            .sum();
        let (out, rows) = (
            self.channel_proj.out_dim as u64,
            self.row_proj.out_dim as u64,
        );
        HeadCost::new(
            params,
            mixers + hw * channels as u64 * out + out * hw * rows,
        )
    }
}

#[cfg(test)]
impl MixVpr {
    /// A small MixVPR for the tests' 5×6 maps, its mixers and norms drawn so that every
    /// parameter matters; the first Linear's biases keep its ReLU inputs positive (a finite
    /// difference across a ReLU's kink is not its derivative).
    pub(crate) fn example(channels: usize) -> MixVpr {
        let shape = MixVprShape {
            out_channels: 3,
            out_rows: 2,
            depth: 2,
            mlp_ratio: 1.5,
        };
        let mut m = MixVpr::new(channels, 5, 6, shape, 9).expect("a valid head");
        let mut r = Rng::new(10);
        for mixer in &mut m.mix {
            for l in [&mut mixer.fc1, &mut mixer.fc2] {
                l.weight
                    .iter_mut()
                    .for_each(|w| *w = r.range_f32(-0.5, 0.5));
                l.bias.iter_mut().for_each(|b| *b = r.range_f32(0.1, 0.3));
            }
            mixer.fc1.bias.iter_mut().for_each(|b| *b += 8.0);
            mixer
                .norm
                .weight
                .iter_mut()
                .for_each(|w| *w = r.range_f32(0.5, 1.5));
        }
        m
    }
}
