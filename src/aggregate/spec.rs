//! What the user asks for ([`AggregatorSpec`]: a method and its sizes, before any fitting)
//! and how it becomes a ready [`Aggregator`] (NetVLAD's k-means needs maps; the heads fixed
//! to a map's channels or size take them from the first training map).

use anyhow::{ensure, Result};
use serde::{Deserialize, Serialize};

use super::convap;
use super::{
    Aggregator, AggregatorKind, Boq, BoqShape, ConvAp, Crn, Gem, L2Mode, Mac, MixVpr, MixVprShape,
    NetVlad, Rmac, Rrm, Salad, SaladShape, Spoc, DEFAULT_ASSIGNMENT_SCALE,
};
use crate::model::FeatureMap;

/// What the user asks for, before fitting (NetVLAD needs data).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AggregatorSpec {
    /// The method.
    pub kind: AggregatorKind,
    /// GeM exponent (GeM only).
    pub gem_p: f32,
    /// Normalisation around pooling (pooling methods only; NetVLAD always normalises
    /// its input).
    pub l2: L2Mode,
    /// NetVLAD cluster count K.
    pub clusters: usize,
    /// k-means iterations for NetVLAD.
    pub kmeans_iters: usize,
    /// Local features sampled from the training maps for NetVLAD.
    pub sample_size: usize,
    /// Seed for sampling and k-means.
    pub seed: u64,
    /// NetVLAD's initial assignment weights are `scale·α·ĉ` (DVGB: 1; vgloc before: 2).
    #[serde(default = "default_assignment_scale")]
    pub assignment_scale: f32,
    /// Conv-AP's and MixVPR's output channels (default: Conv-AP 512, MixVPR 1024).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub out_channels: Option<usize>,
    /// Conv-AP's pooled grid, rows × columns.
    #[serde(default = "default_cells")]
    pub cells: [usize; 2],
    /// MixVPR's sizes (its `out_channels` is overridden by [`out_channels`](Self::out_channels)).
    #[serde(default)]
    pub mixvpr: MixVprShape,
    /// SALAD's sizes (its `clusters` is overridden by [`clusters`](Self::clusters)).
    #[serde(default)]
    pub salad: SaladShape,
    /// BoQ's sizes.
    #[serde(default)]
    pub boq: BoqShape,
    /// A trained or imported head: [`build`](Self::build) returns it as it is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trained: Option<Aggregator>,
}

fn default_cells() -> [usize; 2] {
    [convap::DEFAULT_CELLS; 2]
}

fn default_assignment_scale() -> f32 {
    DEFAULT_ASSIGNMENT_SCALE
}

impl Default for AggregatorSpec {
    /// DVGB's defaults: GeM p=3 on normalised locals; NetVLAD 64 clusters, 100 k-means
    /// iterations on 50 000 sampled features.
    fn default() -> Self {
        AggregatorSpec {
            kind: AggregatorKind::Gem,
            gem_p: 3.0,
            l2: L2Mode::BeforePool,
            clusters: 64,
            kmeans_iters: 100,
            sample_size: 50_000,
            seed: 0,
            assignment_scale: DEFAULT_ASSIGNMENT_SCALE,
            out_channels: None,
            cells: default_cells(),
            mixvpr: MixVprShape::default(),
            salad: SaladShape::default(),
            boq: BoqShape::default(),
            trained: None,
        }
    }
}

impl AggregatorSpec {
    /// Whether [`build`](Self::build) needs training maps (NetVLAD).
    pub fn needs_training(&self) -> bool {
        self.trained.is_none()
            && matches!(
                self.kind,
                AggregatorKind::Netvlad
                    | AggregatorKind::Crn
                    | AggregatorKind::Rrm
                    | AggregatorKind::Convap
                    | AggregatorKind::Mixvpr
                    | AggregatorKind::Salad
                    | AggregatorKind::Boq
            )
    }

    /// Whether [`build`](Self::build) clusters local features sampled from many maps
    /// (NetVLAD's and CRN's k-means). The other heads that [`needs_training`](Self::needs_training)
    /// read one whole map's shape: its channels, and MixVPR its height and width too.
    pub fn needs_samples(&self) -> bool {
        self.trained.is_none() && matches!(self.kind, AggregatorKind::Netvlad | AggregatorKind::Crn)
    }

    /// Builds the aggregator; `training_maps` are database feature maps (sampled locations
    /// for NetVLAD and CRN, which must get at least one, all with the same channel count;
    /// a whole map for the heads that take its shape).
    pub fn build(&self, training_maps: &[FeatureMap]) -> Result<Aggregator> {
        if let Some(head) = &self.trained {
            return Ok(head.clone());
        }
        let l2 = self.l2;
        Ok(match self.kind {
            AggregatorKind::Gem => {
                let p = self.gem_p;
                ensure!(
                    p.is_finite() && p > 0.0,
                    "GeM p must be finite and > 0, got {p}"
                );
                Aggregator::Gem(Gem { p, l2, fc: None })
            }
            AggregatorKind::Mac => Aggregator::Mac(Mac { l2 }),
            AggregatorKind::Spoc => Aggregator::Spoc(Spoc { l2 }),
            AggregatorKind::Rmac => Aggregator::Rmac(Rmac { l2 }),
            AggregatorKind::Netvlad => Aggregator::Netvlad(self.fit_netvlad(training_maps)?),
            AggregatorKind::Crn => {
                Aggregator::Crn(Crn::new(self.fit_netvlad(training_maps)?, self.seed))
            }
            AggregatorKind::Rrm => {
                Aggregator::Rrm(Rrm::new(first(training_maps)?.channels, self.seed)?)
            }
            AggregatorKind::Convap => {
                let [s1, s2] = self.cells;
                let out = self.out_channels.unwrap_or(convap::DEFAULT_OUT);
                let c = first(training_maps)?.channels;
                Aggregator::Convap(ConvAp::new(c, out, s1, s2, self.seed)?)
            }
            AggregatorKind::Mixvpr => {
                let map = first(training_maps)?;
                let shape = MixVprShape {
                    out_channels: self.out_channels.unwrap_or(self.mixvpr.out_channels),
                    ..self.mixvpr
                };
                let (c, h, w) = (map.channels, map.height, map.width);
                Aggregator::Mixvpr(MixVpr::new(c, h, w, shape, self.seed)?)
            }
            AggregatorKind::Salad => {
                let shape = SaladShape {
                    clusters: self.clusters,
                    ..self.salad
                };
                let c = first(training_maps)?.channels;
                Aggregator::Salad(Salad::new(c, shape, self.seed)?)
            }
            AggregatorKind::Boq => {
                let c = first(training_maps)?.channels;
                Aggregator::Boq(Boq::new(c, self.boq, self.seed)?)
            }
        })
    }

    fn fit_netvlad(&self, training_maps: &[FeatureMap]) -> Result<NetVlad> {
        NetVlad::fit_maps(
            training_maps,
            self.clusters,
            self.kmeans_iters,
            self.sample_size,
            self.seed,
            self.assignment_scale,
        )
    }
}

/// The first of the maps a head is sized on.
fn first(maps: &[FeatureMap]) -> Result<&FeatureMap> {
    maps.first()
        .ok_or_else(|| anyhow::anyhow!("this head needs a feature map for its size"))
}
