//! NetVLAD, initialised as DVGB does with `vladv2=False`: k-means centroids of sampled,
//! L2-normalised local features, a softmax sharpness `alpha` from their spread, and a 1×1
//! soft-assignment conv (no bias) of weights `alpha·ĉ_k`. Training (`vgloc train`) moves the
//! conv weights and the centroids independently, through the training engine's copy of
//! [`NetVlad::forward`] (tested equal to it).

use anyhow::{ensure, Result};
use faer::MatRef;
use serde::{Deserialize, Serialize};

use super::cost::HeadCost;
use super::head::{self, Head};
use super::kmeans::kmeans;
use super::{check_map, l2_normalize, matmul, matmul_abt, AggregatorKind};
use crate::model::FeatureMap;
use crate::rng::Rng;
use crate::trainable::{Array, Layer, Param};

/// Locations DVGB samples from each image for clustering.
const LOCATIONS_PER_IMAGE: usize = 100;

/// Factor on `alpha·ĉ_k` in the initial assignment weights: DVGB's `vladv2=False` conv is
/// `α·ĉ` (1). vgloc used 2α before training existed; `--netvlad-alpha-scale 2` keeps it.
pub const DEFAULT_ASSIGNMENT_SCALE: f32 = 1.0;

/// The factor of databases written before the assignment weights were stored: 2α·ĉ.
const LEGACY_ASSIGNMENT_SCALE: f32 = 2.0;

/// Divides `v` by `max(‖v‖, 1e-12)`, as `F.normalize` (used for local and VLAD rows).
fn normalize_rows(data: &mut [f32], dim: usize) {
    data.chunks_exact_mut(dim).for_each(l2_normalize);
}

/// Samples about `total` L2-normalised local features for clustering, as DVGB does: 100
/// random locations from each of `ceil(total/100)` random maps (all maps if fewer; all
/// locations of a map with fewer than 100), truncated to `total`. Returns the row-major
/// n×C sample and C. Maps with a channel count other than the first map's, or with no
/// locations, are skipped ([`super::AggregatorSpec::build`] rejects them first).
pub fn sample_local_features(maps: &[FeatureMap], total: usize, seed: u64) -> (Vec<f32>, usize) {
    let channels = maps.first().map_or(0, |m| m.channels);
    let mut rng = Rng::new(seed);
    let images = rng.sample_indices(maps.len(), total.div_ceil(LOCATIONS_PER_IMAGE));
    let mut out = Vec::with_capacity(total.min(images.len() * LOCATIONS_PER_IMAGE) * channels);
    for &i in &images {
        let map = &maps[i];
        if map.channels != channels || map.data.len() != channels * map.locations() {
            continue;
        }
        for loc in rng.sample_indices(map.locations(), LOCATIONS_PER_IMAGE) {
            let mut x = map.local(loc);
            l2_normalize(&mut x);
            out.extend(x);
        }
    }
    out.truncate(total * channels);
    (out, channels)
}

/// A fitted (and possibly trained) NetVLAD layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(from = "NetVladFields")]
pub struct NetVlad {
    /// Number of clusters K.
    pub clusters: usize,
    /// Local feature dimension C.
    pub channels: usize,
    /// K×C row-major centroids (unnormalised): the residual anchors.
    pub centroids: Vec<f32>,
    /// Softmax sharpness found at initialisation (informative once trained).
    pub alpha: f32,
    /// K×C row-major soft-assignment weights: logits are `x̂·w_k` (DVGB's 1×1 conv).
    pub assignment: Vec<f32>,
}

/// The stored form: databases written before `assignment` existed used `2α·ĉ`.
#[derive(Deserialize)]
struct NetVladFields {
    clusters: usize,
    channels: usize,
    centroids: Vec<f32>,
    alpha: f32,
    #[serde(default)]
    assignment: Option<Vec<f32>>,
}

impl From<NetVladFields> for NetVlad {
    fn from(f: NetVladFields) -> Self {
        let assignment = f.assignment.unwrap_or_else(|| {
            scaled_unit_rows(&f.centroids, f.channels, LEGACY_ASSIGNMENT_SCALE * f.alpha)
        });
        NetVlad {
            clusters: f.clusters,
            channels: f.channels,
            centroids: f.centroids,
            alpha: f.alpha,
            assignment,
        }
    }
}

/// `scale · ĉ_k` for each row of `centroids` (rows of a zero-channel matrix stay empty).
fn scaled_unit_rows(centroids: &[f32], channels: usize, scale: f32) -> Vec<f32> {
    let mut w = centroids.to_vec();
    if channels > 0 {
        normalize_rows(&mut w, channels);
    }
    w.iter_mut().for_each(|v| *v *= scale);
    w
}

impl NetVlad {
    /// Fits on `sample` (n×`channels`, row-major; normalised here if it is not yet):
    /// k-means for the centroids, then `alpha = −ln(0.01) / mean(top1 − top2)` of the
    /// normalised-centroid dot products, and assignment weights `scale·alpha·ĉ_k`
    /// ([`DEFAULT_ASSIGNMENT_SCALE`] is DVGB's). With one cluster the assignment is always
    /// 1 and alpha is set to 1.
    pub fn fit(
        sample: &[f32],
        channels: usize,
        clusters: usize,
        iters: usize,
        seed: u64,
        scale: f32,
    ) -> Result<NetVlad> {
        ensure!(
            scale.is_finite() && scale > 0.0,
            "NetVLAD assignment scale must be finite and > 0, got {scale}"
        );
        ensure!(channels > 0, "NetVLAD needs channels > 0");
        ensure!(clusters >= 1, "NetVLAD needs clusters >= 1, got {clusters}");
        ensure!(
            sample.len().is_multiple_of(channels),
            "NetVLAD sample has {} values, not a multiple of {channels} channels",
            sample.len()
        );
        let n = sample.len() / channels;
        ensure!(
            n >= clusters,
            "NetVLAD needs at least {clusters} sampled features (one per cluster), got {n}"
        );
        let mut x = sample.to_vec();
        normalize_rows(&mut x, channels);
        let centroids = kmeans(&x, channels, clusters, iters, seed)?;
        let alpha = if clusters == 1 {
            1.0
        } else {
            let mut chat = centroids.clone();
            normalize_rows(&mut chat, channels);
            let dots = matmul_abt(&x, n, channels, &chat, clusters);
            let gap: f64 = dots
                .chunks_exact(clusters)
                .map(|row| {
                    let (mut top1, mut top2) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
                    for &d in row {
                        if d > top1 {
                            (top1, top2) = (d, top1);
                        } else if d > top2 {
                            top2 = d;
                        }
                    }
                    f64::from(top1 - top2)
                })
                .sum::<f64>()
                / n as f64;
            ensure!(
                gap > 1e-12,
                "NetVLAD cannot set alpha: sampled features are equally close to their two nearest \
                 centroids (mean gap {gap:e}); the training maps are degenerate"
            );
            (-(0.01f64.ln()) / gap) as f32
        };
        let assignment = scaled_unit_rows(&centroids, channels, scale * alpha);
        Ok(NetVlad {
            clusters,
            channels,
            centroids,
            alpha,
            assignment,
        })
    }

    /// Fits on local features sampled from `maps` (database feature maps) as DVGB does:
    /// [`sample_local_features`] then [`NetVlad::fit`]. Fails if `maps` is empty, a map is
    /// empty or inconsistent, or the maps disagree on channels.
    pub fn fit_maps(
        maps: &[FeatureMap],
        clusters: usize,
        iters: usize,
        sample_size: usize,
        seed: u64,
        scale: f32,
    ) -> Result<NetVlad> {
        ensure!(clusters >= 1, "NetVLAD needs clusters >= 1, got {clusters}");
        ensure!(
            !maps.is_empty(),
            "NetVLAD needs training feature maps (database images) to fit its clusters, got none"
        );
        for map in maps {
            check_map(map)?;
            ensure!(
                map.channels == maps[0].channels,
                "NetVLAD training maps disagree on channels: {} vs {}",
                map.channels,
                maps[0].channels
            );
        }
        let (sample, channels) = sample_local_features(maps, sample_size, seed);
        NetVlad::fit(&sample, channels, clusters, iters, seed, scale)
    }

    /// The L2-normalised K·C descriptor of `map`: soft-assigned residuals of its
    /// normalised locals to the centroids, intra-normalised per cluster, k-major.
    pub fn forward(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        self.forward_weighted(map, None)
    }

    /// [`forward`](Self::forward) with each location's soft assignment multiplied by
    /// `mask[l]` (CRN's reweighting), when given.
    pub fn forward_weighted(&self, map: &FeatureMap, mask: Option<&[f32]>) -> Result<Vec<f32>> {
        let (k, c, l) = (self.clusters, self.channels, map.locations());
        ensure!(
            map.channels == c,
            "feature map has {} channels but NetVLAD was fitted on {c}",
            map.channels
        );
        ensure!(
            l > 0 && map.data.len() == c * l,
            "feature map is empty or inconsistent: nothing to aggregate"
        );
        ensure!(
            k >= 1 && self.centroids.len() == k * c,
            "NetVLAD has {} centroid values, expected {k}×{c}",
            self.centroids.len()
        );
        ensure!(
            self.assignment.len() == k * c,
            "NetVLAD has {} assignment weights, expected {k}×{c}",
            self.assignment.len()
        );
        ensure!(
            mask.is_none_or(|m| m.len() == l),
            "the reweighting mask has {} values for {l} locations",
            mask.map_or(0, <[f32]>::len)
        );
        let mut x = map.locals_row_major();
        normalize_rows(&mut x, c);
        // L×K soft assignment, softmax over clusters (max subtracted for stability).
        let mut a = matmul_abt(&x, l, c, &self.assignment, k);
        for row in a.chunks_exact_mut(k) {
            let top = row.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v));
            let mut sum = 0.0;
            for v in row.iter_mut() {
                *v = (*v - top).exp();
                sum += *v;
            }
            row.iter_mut().for_each(|v| *v /= sum);
        }
        if let Some(mask) = mask {
            for (row, m) in a.chunks_exact_mut(k).zip(mask) {
                row.iter_mut().for_each(|v| *v *= m);
            }
        }
        // V_k = Σ_l a_lk x̂_l − (Σ_l a_lk) c_k, the first term as one K×C product.
        let mut v = matmul(
            MatRef::from_row_major_slice(&a, l, k).transpose(),
            MatRef::from_row_major_slice(&x, l, c),
        );
        let mut mass = vec![0.0f32; k];
        for row in a.chunks_exact(k) {
            mass.iter_mut().zip(row).for_each(|(m, w)| *m += w);
        }
        for ((vk, ck), m) in v
            .chunks_exact_mut(c)
            .zip(self.centroids.chunks_exact(c))
            .zip(&mass)
        {
            vk.iter_mut().zip(ck).for_each(|(a, b)| *a -= m * b);
            l2_normalize(vk);
        }
        l2_normalize(&mut v);
        Ok(v)
    }
}

impl Layer for NetVlad {
    fn label(&self) -> String {
        format!("netvlad(k={})", self.clusters)
    }

    fn params(&self) -> Vec<Param<'_>> {
        let kc = [self.clusters, self.channels];
        vec![
            Param::new("assignment", &kc, &self.assignment),
            Param::new("centroids", &kc, &self.centroids),
        ]
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        vec![&mut self.assignment, &mut self.centroids]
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
        let (b, c, h, w) = x.dims4()?;
        vlad_graph(&x.reshape((b, c, h * w))?, vars, None)
    }
}

/// NetVLAD over the locals (B×C×L) with `vars`' `assignment` and `centroids`: assignment
/// logits `x̂·w_k`, softmax over clusters (each location's weights times `mask` when given,
/// B×L), residual sums to the centroids, intra- and final L2 normalisation; B×(K·C),
/// k-major. CRN and SeqVLAD run it on their own locals.
#[cfg(feature = "train")]
pub fn vlad_graph(
    locals: &candle_core::Tensor,
    vars: &crate::trainable::graph::Vars,
    mask: Option<&candle_core::Tensor>,
) -> Result<candle_core::Tensor> {
    use crate::trainable::graph::ops::{l2_normalize, softmax};
    let (assignment, centroids) = (vars.get("assignment")?, vars.get("centroids")?);
    let (b, c, _) = locals.dims3()?;
    let (k, kc) = assignment.dims2()?;
    ensure!(
        kc == c,
        "feature maps have {c} channels but NetVLAD was fitted on {kc}"
    );
    let x = l2_normalize(locals, 1)?;
    let logits = assignment.broadcast_matmul(&x)?; // B×K×L
    let mut a = softmax(&logits, 1)?;
    if let Some(m) = mask {
        a = a.broadcast_mul(&m.unsqueeze(1)?)?;
    }
    let sums = a.matmul(&x.transpose(1, 2)?)?; // B×K×C
    let mass = a.sum_keepdim(2)?; // B×K×1
    let v = sums.sub(&mass.broadcast_mul(&centroids.unsqueeze(0)?)?)?;
    let v = l2_normalize(&v, 2)?.reshape((b, k * c))?;
    Ok(l2_normalize(&v, 1)?)
}

impl Head for NetVlad {
    fn kind(&self) -> AggregatorKind {
        AggregatorKind::Netvlad
    }

    fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        self.forward(map)
    }

    fn channels(&self) -> Option<usize> {
        Some(self.channels)
    }

    fn output_dim(&self, _channels: usize) -> usize {
        self.clusters * self.channels
    }

    fn cost(&self, channels: usize, height: usize, width: usize) -> HeadCost {
        // Assignment logits and residual sums: two L×C by C×K products.
        let (l, c) = ((height * width) as u64, channels as u64);
        HeadCost::new(2 * self.centroids.len(), 2 * l * c * self.clusters as u64)
    }
}

#[cfg(test)]
impl NetVlad {
    /// A NetVLAD of 3 clusters fitted on random `channels`-channel maps.
    pub(crate) fn example(channels: usize) -> NetVlad {
        let maps: Vec<_> = (0..4)
            .map(|s| super::pooling::tests::random_map(channels, 3, 4, s))
            .collect();
        NetVlad::fit_maps(&maps, 3, 100, 48, 0, DEFAULT_ASSIGNMENT_SCALE).expect("a fit")
    }
}

#[cfg(test)]
mod tests;
