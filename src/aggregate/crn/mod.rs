//! CRN (Kim et al. 2017, "Learned contextual feature reweighting"), as the deep visual
//! geo-localization benchmark's `CRN`: NetVLAD whose soft assignment is reweighted per
//! location by a mask computed from the map's context.
//!
//! The mask: the normalised map average-pooled 3×3 with stride 2 (`ceil_mode`, no padding);
//! context filters 3×3 (32), 5×5 (32) and 7×7 (20), concatenated and ReLU'd; a 1×1 fusion
//! to one channel (weights 1, bias 0, frozen in the benchmark) and ReLU; bilinear upsampling
//! back to the map's size. The benchmark upsamples by 2, which fits only even sizes; vgloc
//! upsamples to the map's own size, the same thing for even sizes and defined for odd ones.
//! Pooling and upsampling are separable linear maps, written as matrices ([`pool_matrix`],
//! [`upsample_matrix`]) that the training engine uses too.

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::cost::HeadCost;
use super::head::{self, Head};
use super::netvlad::NetVlad;
use super::{matmul_abt, AggregatorKind};
use crate::model::FeatureMap;
use crate::rng::Rng;
use crate::trainable::{Array, Layer, Param};

/// The context filters' (kernel size, output channels), the benchmark's.
pub const CONTEXT_FILTERS: [(usize, usize); 3] = [(3, 32), (5, 32), (7, 20)];

/// A 2-D convolution with zero padding `k / 2` (the output keeps the input's size).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Conv {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Kernel side (odd).
    pub kernel: usize,
    /// `out × in × k × k` weights, row-major (PyTorch's layout).
    pub weight: Vec<f32>,
    /// `out` biases.
    pub bias: Vec<f32>,
}

impl Conv {
    /// Xavier-normal weights and zero biases (the benchmark's CRN initialisation).
    pub fn xavier(in_channels: usize, out_channels: usize, kernel: usize, rng: &mut Rng) -> Conv {
        let kk = kernel * kernel;
        let std = (2.0 / ((in_channels + out_channels) * kk) as f64).sqrt() as f32;
        let weight = (0..out_channels * in_channels * kk)
            .map(|_| rng.normal() * std)
            .collect();
        Conv {
            in_channels,
            out_channels,
            kernel,
            weight,
            bias: vec![0.0; out_channels],
        }
    }

    /// Checks the stored sizes.
    pub fn check(&self) -> Result<()> {
        let k = self.kernel;
        ensure!(
            k % 2 == 1
                && self.weight.len() == self.out_channels * self.in_channels * k * k
                && self.bias.len() == self.out_channels,
            "convolution {}→{} {k}×{k} has {} weights and {} biases",
            self.in_channels,
            self.out_channels,
            self.weight.len(),
            self.bias.len()
        );
        Ok(())
    }

    /// The output (out × h × w) of the input `x` (in × h × w), through im2col and one product.
    pub fn apply(&self, x: &[f32], h: usize, w: usize) -> Vec<f32> {
        let (k, c) = (self.kernel, self.in_channels);
        let r = (k / 2) as isize;
        let mut cols = vec![0.0f32; h * w * c * k * k];
        for (loc, col) in cols.chunks_exact_mut(c * k * k).enumerate() {
            let (y, x0) = ((loc / w) as isize, (loc % w) as isize);
            for ch in 0..c {
                for dy in 0..k {
                    let yy = y + dy as isize - r;
                    if yy < 0 || yy >= h as isize {
                        continue;
                    }
                    for dx in 0..k {
                        let xx = x0 + dx as isize - r;
                        if xx >= 0 && xx < w as isize {
                            col[(ch * k + dy) * k + dx] =
                                x[(ch * h + yy as usize) * w + xx as usize];
                        }
                    }
                }
            }
        }
        let per_loc = matmul_abt(&cols, h * w, c * k * k, &self.weight, self.out_channels);
        let mut out = vec![0.0f32; self.out_channels * h * w];
        for (loc, row) in per_loc.chunks_exact(self.out_channels).enumerate() {
            for (o, v) in row.iter().enumerate() {
                out[o * h * w + loc] = v + self.bias[o];
            }
        }
        out
    }
}

/// A CRN layer: NetVLAD plus the context filters and their fusion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Crn {
    /// The NetVLAD layer whose assignment the mask reweights.
    pub vlad: NetVlad,
    /// The context filters, in [`CONTEXT_FILTERS`] order.
    pub filters: Vec<Conv>,
    /// The 1×1 fusion to one channel (84 → 1).
    pub fusion: Conv,
}

/// The rows × `n` matrix of a 3-wide, stride-2 average pool in `ceil_mode` along a side of
/// `n`: each row averages its window's in-bounds cells (PyTorch's divisor without padding).
pub fn pool_matrix(n: usize) -> (usize, Vec<f32>) {
    // ceil((n − 3) / 2) + 1 windows; a side shorter than the window gets one over all of it.
    let rows = if n < 3 { 1 } else { (n - 3).div_ceil(2) + 1 };
    let mut m = vec![0.0f32; rows * n];
    for (i, row) in m.chunks_exact_mut(n).enumerate() {
        let (start, end) = (2 * i, (2 * i + 3).min(n));
        let share = 1.0 / (end - start) as f32;
        row[start..end].iter_mut().for_each(|v| *v = share);
    }
    (rows, m)
}

/// The `n_out` × `n_in` matrix of bilinear upsampling (`align_corners=False`).
pub fn upsample_matrix(n_out: usize, n_in: usize) -> Vec<f32> {
    let scale = n_in as f32 / n_out as f32;
    let mut m = vec![0.0f32; n_out * n_in];
    for (i, row) in m.chunks_exact_mut(n_in).enumerate() {
        let src = ((i as f32 + 0.5) * scale - 0.5).max(0.0);
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let t = src - i0 as f32;
        row[i0] += 1.0 - t;
        row[i1] += t;
    }
    m
}

/// `a (r×n) · x (n×m)`, row-major.
fn left(a: &[f32], r: usize, x: &[f32], n: usize, m: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; r * m];
    for (orow, arow) in out.chunks_exact_mut(m).zip(a.chunks_exact(n)) {
        for (&aij, xrow) in arow.iter().zip(x.chunks_exact(m)) {
            if aij != 0.0 {
                orow.iter_mut().zip(xrow).for_each(|(o, v)| *o += aij * v);
            }
        }
    }
    out
}

/// `x (n×m) · bᵀ` for `b` (q×m): n×q.
fn right(x: &[f32], n: usize, m: usize, b: &[f32], q: usize) -> Vec<f32> {
    matmul_abt(x, n, m, b, q)
}

impl Crn {
    /// A CRN over a fitted NetVLAD: Xavier-normal context filters from `seed`, the fusion
    /// at weights 1 and bias 0.
    pub fn new(vlad: NetVlad, seed: u64) -> Crn {
        let mut rng = Rng::new(seed);
        let c = vlad.channels;
        let filters = CONTEXT_FILTERS
            .iter()
            .map(|&(k, out)| Conv::xavier(c, out, k, &mut rng))
            .collect();
        let fused: usize = CONTEXT_FILTERS.iter().map(|f| f.1).sum();
        Crn {
            vlad,
            filters,
            fusion: Conv {
                in_channels: fused,
                out_channels: 1,
                kernel: 1,
                weight: vec![1.0; fused],
                bias: vec![0.0],
            },
        }
    }

    /// Checks the layers' sizes against each other.
    pub fn check(&self) -> Result<()> {
        ensure!(
            self.filters.len() == CONTEXT_FILTERS.len(),
            "CRN has {} context filters, expected {}",
            self.filters.len(),
            CONTEXT_FILTERS.len()
        );
        let mut fused = 0;
        for (f, &(k, out)) in self.filters.iter().zip(&CONTEXT_FILTERS) {
            f.check()?;
            ensure!(
                f.kernel == k && f.out_channels == out && f.in_channels == self.vlad.channels,
                "CRN's {k}×{k} context filter is {}→{} {}×{}",
                f.in_channels,
                f.out_channels,
                f.kernel,
                f.kernel
            );
            fused += out;
        }
        self.fusion.check()?;
        ensure!(
            self.fusion.kernel == 1
                && self.fusion.in_channels == fused
                && self.fusion.out_channels == 1,
            "CRN's fusion must be 1×1 from {fused} channels to 1"
        );
        Ok(())
    }

    /// Every parameter, frozen fusion included (what PyTorch's `parameters()` counts).
    pub fn parameter_count(&self) -> usize {
        let conv = |c: &Conv| c.weight.len() + c.bias.len();
        2 * self.vlad.centroids.len()
            + self.filters.iter().map(conv).sum::<usize>()
            + conv(&self.fusion)
    }

    /// The reweighting mask (H·W) of the locally L2-normalised map `xn` (C×H×W).
    pub fn mask(&self, xn: &[f32], h: usize, w: usize) -> Vec<f32> {
        let c = self.vlad.channels;
        let (ph, py) = pool_matrix(h);
        let (pw, px) = pool_matrix(w);
        let pooled: Vec<f32> = xn
            .chunks_exact(h * w)
            .flat_map(|plane| right(&left(&py, ph, plane, h, w), ph, w, &px, pw))
            .collect();
        debug_assert_eq!(pooled.len(), c * ph * pw);
        let mut context: Vec<f32> = self
            .filters
            .iter()
            .flat_map(|f| f.apply(&pooled, ph, pw))
            .collect();
        context.iter_mut().for_each(|v| *v = v.max(0.0));
        let mut small = self.fusion.apply(&context, ph, pw);
        small.iter_mut().for_each(|v| *v = v.max(0.0));
        let (uy, ux) = (upsample_matrix(h, ph), upsample_matrix(w, pw));
        right(&left(&uy, h, &small, ph, pw), h, pw, &ux, w)
    }

    /// The L2-normalised K·C descriptor of `map`.
    pub fn forward(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        self.check()?;
        ensure!(
            map.channels == self.vlad.channels && map.data.len() == map.channels * map.locations(),
            "feature map has {} channels but CRN was fitted on {}",
            map.channels,
            self.vlad.channels
        );
        let (h, w, hw) = (map.height, map.width, map.locations());
        let mut xn = map.data.clone();
        let mut norms = vec![0.0f32; hw];
        for plane in xn.chunks_exact(hw) {
            norms.iter_mut().zip(plane).for_each(|(n, v)| *n += v * v);
        }
        let inv: Vec<f32> = norms
            .iter()
            .map(|n| 1.0 / n.sqrt().max(super::NORM_EPS))
            .collect();
        for plane in xn.chunks_exact_mut(hw) {
            plane.iter_mut().zip(&inv).for_each(|(v, s)| *v *= s);
        }
        let mask = self.mask(&xn, h, w);
        self.vlad.forward_weighted(map, Some(&mask))
    }
}

impl Layer for Crn {
    fn label(&self) -> String {
        format!("crn(k={})", self.vlad.clusters)
    }

    /// NetVLAD's, then each context filter's (the 1×1 fusion stays fixed, as the benchmark
    /// freezes it).
    fn params(&self) -> Vec<Param<'_>> {
        let mut out = self.vlad.params();
        for (i, f) in self.filters.iter().enumerate() {
            let k = f.kernel;
            let shape = [f.out_channels, f.in_channels, k, k];
            out.push(Param::new(format!("filters.{i}.weight"), &shape, &f.weight));
            out.push(Param::new(
                format!("filters.{i}.bias"),
                &[f.out_channels],
                &f.bias,
            ));
        }
        out
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        let mut out = self.vlad.params_mut();
        for f in &mut self.filters {
            out.push(&mut f.weight);
            out.push(&mut f.bias);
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
        self.check()?;
        let (b, c, h, w) = x.dims4()?;
        let mask = self.mask_graph(x, vars)?.reshape((b, h * w))?;
        super::netvlad::vlad_graph(&x.reshape((b, c, h * w))?, vars, Some(&mask))
    }
}

#[cfg(feature = "train")]
impl Crn {
    /// The mask (B×1×H×W) of the maps `x` (B×C×H×W): pool, the context filters of `vars`,
    /// ReLU, the fixed fusion, ReLU, bilinear upsampling.
    fn mask_graph(
        &self,
        x: &candle_core::Tensor,
        vars: &crate::trainable::graph::Vars,
    ) -> Result<candle_core::Tensor> {
        use crate::trainable::graph::ops::{constant, l2_normalize};
        let (_, _, h, w) = x.dims4()?;
        let xn = l2_normalize(x, 1)?;
        let (ph, py) = pool_matrix(h);
        let (pw, px) = pool_matrix(w);
        let py = constant(&py, &[ph, h])?;
        let pxt = constant(&px, &[pw, w])?.t()?;
        let pooled = py.broadcast_matmul(&xn)?.broadcast_matmul(&pxt)?;
        let mut context = Vec::with_capacity(self.filters.len());
        for (i, f) in self.filters.iter().enumerate() {
            let weight = vars.get(&format!("filters.{i}.weight"))?;
            let bias = vars
                .get(&format!("filters.{i}.bias"))?
                .reshape((1, (), 1, 1))?;
            let y = pooled.conv2d(weight, f.kernel / 2, 1, 1, 1)?;
            context.push(y.broadcast_add(&bias)?);
        }
        let g = candle_core::Tensor::cat(&context, 1)?.relu()?;
        let fusion = constant(&self.fusion.weight, &[1, self.fusion.in_channels, 1, 1])?;
        let small = g
            .conv2d(&fusion, 0, 1, 1, 1)?
            .affine(1.0, f64::from(self.fusion.bias[0]))?
            .relu()?;
        let uy = constant(&upsample_matrix(h, ph), &[h, ph])?;
        let uxt = constant(&upsample_matrix(w, pw), &[w, pw])?.t()?;
        Ok(uy.broadcast_matmul(&small)?.broadcast_matmul(&uxt)?)
    }
}

impl Head for Crn {
    fn kind(&self) -> AggregatorKind {
        AggregatorKind::Crn
    }

    fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        self.forward(map)
    }

    fn channels(&self) -> Option<usize> {
        Some(self.vlad.channels)
    }

    fn output_dim(&self, _channels: usize) -> usize {
        self.vlad.clusters * self.vlad.channels
    }

    fn cost(&self, channels: usize, height: usize, width: usize) -> HeadCost {
        let (ph, _) = pool_matrix(height);
        let (pw, _) = pool_matrix(width);
        let small = (ph * pw) as u64;
        let filters: u64 = (self.filters.iter())
            .chain(std::iter::once(&self.fusion))
            .map(|f| (f.in_channels * f.out_channels * f.kernel * f.kernel) as u64)
            .sum();
        let vlad = self.vlad.cost(channels, height, width);
        HeadCost::new(self.parameter_count(), vlad.flops / 2 + small * filters)
    }
}

#[cfg(test)]
impl Crn {
    /// A CRN over [`NetVlad::example`] whose context biases keep the ReLUs away from their
    /// kink (where a finite difference across it is not the derivative) and exercise the
    /// bias gradients.
    pub(crate) fn example(channels: usize) -> Crn {
        let mut crn = Crn::new(NetVlad::example(channels), 4);
        for f in &mut crn.filters {
            f.bias.iter_mut().for_each(|b| *b = 0.5);
        }
        crn
    }
}

#[cfg(test)]
mod tests;
