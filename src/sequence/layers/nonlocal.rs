//! Non-local blocks (Wang et al. 2018; thesis §5.3.6, Table 6.5) on the frames' feature
//! maps before SeqVLAD. Each block is the embedded-Gaussian form
//! `z_i = x_i + r · W_z Σ_j softmax_j(θ(x_i)·φ(x_j)) g(x_j)`, with θ, φ, g pointwise
//! `C → C'` projections (1×1 / 1×1×1 convolutions: the channel bottleneck), `W_z` back to
//! `C`, and `r` the residual weight. What `j` ranges over is the block's kind:
//!
//! - spatial (`2d`): the locations of the same frame;
//! - temporal: the same location in every frame of the sequence (`2d+t` is a spatial block
//!   then a temporal one);
//! - spatio-temporal (`3d`): every location of every frame.
//!
//! No positional encoding: every kind is equivariant to the frames' order, so SeqVLAD after
//! it stays order-free. `W_z` starts at zero (Wang et al. zero the BatchNorm after it), so
//! an untrained block is the identity and training starts from plain SeqVLAD.

use anyhow::{ensure, Result};
use faer::MatRef;
use serde::{Deserialize, Serialize};

use crate::aggregate::{matmul, matmul_abt, Linear};
use crate::model::FeatureMap;
use crate::trainable::{Array, Layer, Param};

named_enum! {
    /// Which non-local blocks run before SeqVLAD.
    NonLocalMode("non-local mode") {
        /// One spatial block.
        Spatial = "2d",
        /// A spatial block, then a temporal one.
        SpatialTemporal = "2d+t",
        /// One block over all locations of all frames.
        SpatioTemporal = "3d",
    }
}

named_enum! {
    /// The positions one block attends over.
    Attend("attention span") {
        /// The locations of the same frame.
        Spatial = "spatial",
        /// The same location across the frames.
        Temporal = "temporal",
        /// Every location of every frame.
        All = "all",
    }
}

impl NonLocalMode {
    /// Its blocks' kinds, in the order they run.
    pub fn attends(self) -> &'static [Attend] {
        match self {
            NonLocalMode::Spatial => &[Attend::Spatial],
            NonLocalMode::SpatialTemporal => &[Attend::Spatial, Attend::Temporal],
            NonLocalMode::SpatioTemporal => &[Attend::All],
        }
    }
}

/// One embedded-Gaussian non-local block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NonLocalBlock {
    /// What it attends over.
    pub attend: Attend,
    /// `C → C'` queries.
    pub theta: Linear,
    /// `C → C'` keys.
    pub phi: Linear,
    /// `C → C'` values.
    pub g: Linear,
    /// `C' → C` back to the map's channels (`W_z`).
    pub out: Linear,
    /// The residual weight `r` (fixed, not trained; Table 6.5's 1 or 2).
    pub residual: f32,
}

/// The non-local blocks of one [`NonLocalMode`], in the order they run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NonLocal {
    /// Which blocks.
    pub mode: NonLocalMode,
    /// The blocks.
    pub blocks: Vec<NonLocalBlock>,
}

impl NonLocalBlock {
    fn new(
        attend: Attend,
        channels: usize,
        inner: usize,
        residual: f32,
        seed: u64,
    ) -> Result<Self> {
        let mut out = Linear::init(inner, channels, seed + 3)?;
        out.weight.iter_mut().for_each(|w| *w = 0.0);
        out.bias.iter_mut().for_each(|b| *b = 0.0);
        Ok(NonLocalBlock {
            attend,
            theta: Linear::init(channels, inner, seed)?,
            phi: Linear::init(channels, inner, seed + 1)?,
            g: Linear::init(channels, inner, seed + 2)?,
            out,
            residual,
        })
    }

    /// Map channels C.
    pub fn channels(&self) -> usize {
        self.theta.in_dim
    }

    /// Bottleneck channels C'.
    pub fn inner(&self) -> usize {
        self.theta.out_dim
    }

    fn check(&self) -> Result<()> {
        let (c, k) = (self.channels(), self.inner());
        self.theta.check(c)?;
        self.phi.check(c)?;
        self.g.check(c)?;
        self.out.check(k)?;
        ensure!(
            [self.phi.out_dim, self.g.out_dim, self.out.in_dim] == [k; 3] && self.out.out_dim == c,
            "a non-local block's projections disagree on its channels"
        );
        ensure!(self.residual.is_finite(), "a non-finite residual weight");
        Ok(())
    }

    /// The block over `x`: F·L tokens of C values, frame-major (row `f·L + l`).
    fn forward(&self, x: &[f32], frames: usize, locs: usize) -> Vec<f32> {
        let (c, k, n) = (self.channels(), self.inner(), frames * locs);
        let project = |lin: &Linear| lin.apply_rows(x, n);
        let (theta, phi, g) = (project(&self.theta), project(&self.phi), project(&self.g));
        let groups: Vec<Vec<usize>> = match self.attend {
            Attend::Spatial => (0..frames)
                .map(|f| (f * locs..(f + 1) * locs).collect())
                .collect(),
            Attend::Temporal => (0..locs)
                .map(|l| (0..frames).map(|f| f * locs + l).collect())
                .collect(),
            Attend::All => vec![(0..n).collect()],
        };
        let mut y = vec![0f32; n * k];
        for rows in groups {
            let gather = |m: &[f32]| -> Vec<f32> {
                rows.iter()
                    .flat_map(|&r| &m[r * k..(r + 1) * k])
                    .copied()
                    .collect()
            };
            let p = rows.len();
            let mut s = matmul_abt(&gather(&theta), p, k, &gather(&phi), p);
            for row in s.chunks_exact_mut(p) {
                let top = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                row.iter_mut().for_each(|v| *v = (*v - top).exp());
                let sum: f32 = row.iter().sum();
                row.iter_mut().for_each(|v| *v /= sum);
            }
            let gv = gather(&g);
            let att = matmul(
                MatRef::from_row_major_slice(&s, p, p),
                MatRef::from_row_major_slice(&gv, p, k),
            );
            for (i, &r) in rows.iter().enumerate() {
                y[r * k..(r + 1) * k].copy_from_slice(&att[i * k..(i + 1) * k]);
            }
        }
        let mut z = matmul_abt(&y, n, k, &self.out.weight, c);
        for (zr, xr) in z.chunks_exact_mut(c).zip(x.chunks_exact(c)) {
            for ((v, b), xv) in zr.iter_mut().zip(&self.out.bias).zip(xr) {
                *v = xv + self.residual * (*v + b);
            }
        }
        z
    }

    /// Its projections by name: θ, φ, g, `W_z`.
    fn linears(&self) -> [(&'static str, &Linear); 4] {
        [
            ("theta", &self.theta),
            ("phi", &self.phi),
            ("g", &self.g),
            ("out", &self.out),
        ]
    }
}

impl NonLocal {
    /// The blocks of `mode` for maps of `channels`, bottleneck `inner`, residual weight
    /// `residual`; θ, φ, g drawn from `seed` (PyTorch's default), `W_z` zero.
    pub fn new(
        mode: NonLocalMode,
        channels: usize,
        inner: usize,
        residual: f32,
        seed: u64,
    ) -> Result<NonLocal> {
        ensure!(
            channels >= 1 && (1..=channels).contains(&inner),
            "the non-local bottleneck must have 1 to {channels} channels (the map's), got {inner}"
        );
        ensure!(
            residual.is_finite(),
            "the non-local residual weight must be finite"
        );
        let blocks = (mode.attends().iter().enumerate())
            .map(|(i, &a)| NonLocalBlock::new(a, channels, inner, residual, seed + 10 * i as u64))
            .collect::<Result<_>>()?;
        Ok(NonLocal { mode, blocks })
    }

    /// Map channels C.
    pub fn channels(&self) -> usize {
        self.blocks.first().map_or(0, NonLocalBlock::channels)
    }

    /// Checks the blocks against the mode and each other.
    pub fn check(&self) -> Result<()> {
        let got: Vec<Attend> = self.blocks.iter().map(|b| b.attend).collect();
        ensure!(
            got == self.mode.attends(),
            "{} non-local blocks attend {got:?}",
            self.mode
        );
        for b in &self.blocks {
            b.check()?;
            ensure!(
                b.channels() == self.channels(),
                "non-local blocks disagree on channels"
            );
        }
        Ok(())
    }

    /// The maps after the blocks, one per frame, in the frames' order. Every frame must
    /// have the same shape (the temporal and 3D blocks pair locations across frames).
    pub fn apply(&self, maps: &[&FeatureMap]) -> Result<Vec<FeatureMap>> {
        ensure!(!maps.is_empty(), "a sequence needs at least one frame");
        let (c, h, w) = (maps[0].channels, maps[0].height, maps[0].width);
        ensure!(
            maps.iter()
                .all(|m| (m.channels, m.height, m.width) == (c, h, w)),
            "non-local blocks need frames of one map shape"
        );
        ensure!(
            c == self.channels(),
            "the non-local blocks take {}-channel maps, got {c}",
            self.channels()
        );
        let (f, l) = (maps.len(), h * w);
        // Tokens, frame-major: row f·L + loc holds that location's C channels.
        let mut x = vec![0f32; f * l * c];
        for (fi, m) in maps.iter().enumerate() {
            for ch in 0..c {
                for loc in 0..l {
                    x[(fi * l + loc) * c + ch] = m.data[ch * l + loc];
                }
            }
        }
        for b in &self.blocks {
            x = b.forward(&x, f, l);
        }
        (0..f)
            .map(|fi| {
                let mut data = vec![0f32; c * l];
                for loc in 0..l {
                    for ch in 0..c {
                        data[ch * l + loc] = x[(fi * l + loc) * c + ch];
                    }
                }
                FeatureMap::new(c, h, w, data)
            })
            .collect()
    }
}

impl Layer for NonLocal {
    fn label(&self) -> String {
        let b = &self.blocks[0];
        format!(
            "non-local {} ({}→{} channels, residual weight {})",
            self.mode,
            b.channels(),
            b.inner(),
            b.residual
        )
    }

    /// Block after block (`nl{i}.`): θ, φ, g, `W_z`, weight then bias each.
    fn params(&self) -> Vec<Param<'_>> {
        let mut out = Vec::new();
        for (i, b) in self.blocks.iter().enumerate() {
            for (name, l) in b.linears() {
                let shape = [l.out_dim, l.in_dim];
                out.push(Param::new(
                    format!("nl{i}.{name}.weight"),
                    &shape,
                    &l.weight,
                ));
                out.push(Param::new(
                    format!("nl{i}.{name}.bias"),
                    &[l.out_dim],
                    &l.bias,
                ));
            }
        }
        out
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out: Vec<&mut [f32]> = Vec::new();
        for b in &mut self.blocks {
            for l in [&mut b.theta, &mut b.phi, &mut b.g, &mut b.out] {
                out.push(&mut l.weight);
                out.push(&mut l.bias);
            }
        }
        out
    }

    /// B×F×C×H×W maps (B units of F frames) → the same after the blocks.
    fn forward_batch(&self, x: &Array) -> Result<Array> {
        let [_, f, c, h, w] = x.shape[..] else {
            anyhow::bail!("non-local blocks take B×F×C×H×W maps, got {:?}", x.shape)
        };
        let mut out = Vec::with_capacity(x.data.len());
        for unit in x.data.chunks_exact(f * c * h * w) {
            let maps = (unit.chunks_exact(c * h * w))
                .map(|m| FeatureMap::new(c, h, w, m.to_vec()))
                .collect::<Result<Vec<_>>>()?;
            for m in self.apply(&maps.iter().collect::<Vec<_>>())? {
                out.extend(m.data);
            }
        }
        Array::new(&x.shape, out)
    }

    #[cfg(feature = "train")]
    fn graph(
        &self,
        vars: &crate::trainable::graph::Vars,
        x: &candle_core::Tensor,
    ) -> Result<candle_core::Tensor> {
        use crate::trainable::graph::ops::softmax;
        let (b, frames, c, h, w) = x.dims5()?;
        let l = h * w;
        // Tokens (B, F, L, C), frame-major like the service's.
        let mut t = x
            .reshape((b, frames, c, l))?
            .transpose(2, 3)?
            .contiguous()?;
        for (i, block) in self.blocks.iter().enumerate() {
            let project =
                |name: &str, x: &candle_core::Tensor| vars.linear(x, &format!("nl{i}.{name}"));
            let k = block.inner();
            let (theta, phi, g) = (
                project("theta", &t)?,
                project("phi", &t)?,
                project("g", &t)?,
            );
            // Each group of positions that attend to each other becomes one batch row.
            let (groups, group, back) = match block.attend {
                Attend::Spatial => (b * frames, l, false),
                Attend::Temporal => (b * l, frames, true),
                Attend::All => (b, frames * l, false),
            };
            let arrange = |m: candle_core::Tensor| -> candle_core::Result<candle_core::Tensor> {
                let m = if back {
                    m.transpose(1, 2)?.contiguous()?
                } else {
                    m
                };
                m.reshape((groups, group, k))
            };
            let (theta, phi, g) = (arrange(theta)?, arrange(phi)?, arrange(g)?);
            let att = softmax(&theta.matmul(&phi.transpose(1, 2)?.contiguous()?)?, 2)?;
            let y = att.matmul(&g)?;
            let y = match back {
                true => y
                    .reshape((b, l, frames, k))?
                    .transpose(1, 2)?
                    .contiguous()?,
                false => y.reshape((b, frames, l, k))?,
            };
            let z = project("out", &y)?;
            t = (t + z.affine(f64::from(block.residual), 0.0)?)?;
        }
        Ok(t.transpose(2, 3)?
            .contiguous()?
            .reshape((b, frames, c, h, w))?)
    }
}

#[cfg(test)]
impl NonLocal {
    /// Blocks whose `W_z` is drawn too: the start's zero `W_z` is the identity and leaves
    /// θ, φ and g without a gradient, which tests of the forward and backward need.
    pub(crate) fn drawn(mode: NonLocalMode, channels: usize, seed: u64) -> NonLocal {
        let mut nl = NonLocal::new(mode, channels, 2, 1.5, seed).expect("a valid shape");
        let mut r = crate::rng::Rng::new(seed + 1);
        for b in &mut nl.blocks {
            b.out
                .weight
                .iter_mut()
                .for_each(|v| *v = r.range_f32(-1.0, 1.0));
            b.out
                .bias
                .iter_mut()
                .for_each(|v| *v = r.range_f32(-0.5, 0.5));
        }
        nl
    }
}
