//! Aggregation: a backbone feature map (C×H×W local features) → one global descriptor.
//!
//! The methods of the deep visual geo-localization benchmark (DVGB): GeM, MAC, SPoC, R-MAC
//! ([`pooling`]), NetVLAD ([`netvlad`], fitted with [`kmeans`]), CRN ([`crn`]), RRM ([`rrm`]);
//! those trained today: Conv-AP ([`convap`]), MixVPR ([`mixvpr`]), SALAD ([`salad`]); and PCA
//! post-processing ([`pca`]). Each method is one unit implementing [`Head`] (its forward, its
//! training graph, its cost). Every aggregator's output is L2-normalised, since the index
//! searches unit vectors.

pub mod attention;
pub mod boq;
pub mod convap;
pub mod cost;
pub mod crn;
pub mod fc;
pub mod head;
pub mod kmeans;
pub mod mixvpr;
pub mod netvlad;
pub mod packed;
pub mod pca;
pub mod pooling;
pub mod rrm;
pub mod salad;
pub mod spec;

use anyhow::{ensure, Result};
use faer::linalg::matmul::matmul as faer_matmul;
use faer::{Accum, MatMut, MatRef};
use serde::{Deserialize, Serialize};

use crate::model::FeatureMap;
pub use crate::trainable::NORM_EPS;
use crate::trainable::{Array, Layer, Param};
pub use boq::{Boq, BoqShape};
pub use convap::ConvAp;
pub use cost::HeadCost;
pub use crn::Crn;
pub use fc::Linear;
pub use head::Head;
pub use mixvpr::{MixVpr, MixVprShape};
pub use netvlad::{sample_local_features, NetVlad, DEFAULT_ASSIGNMENT_SCALE};
pub use pca::Pca;
pub use pooling::{Gem, Mac, Rmac, Spoc};
pub use rrm::Rrm;
pub use salad::{Salad, SaladShape};
pub use spec::AggregatorSpec;

/// Divides `v` by its L2 norm in place; a zero vector stays zero.
pub fn l2_normalize(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        let inv = 1.0 / norm.max(NORM_EPS);
        v.iter_mut().for_each(|x| *x *= inv);
    }
}

/// Row-major `lhs · rhs` through faer, on faer's global parallelism (rayon by default).
pub fn matmul(lhs: MatRef<'_, f32>, rhs: MatRef<'_, f32>) -> Vec<f32> {
    let (m, n) = (lhs.nrows(), rhs.ncols());
    let mut out = vec![0.0f32; m * n];
    if m > 0 && n > 0 {
        let dst = MatMut::from_row_major_slice_mut(&mut out, m, n);
        faer_matmul(
            dst,
            Accum::Replace,
            lhs,
            rhs,
            1.0,
            faer::get_global_parallelism(),
        );
    }
    out
}

/// Row-major `a · bᵀ` for row-major `a` (m×k) and `b` (n×k): all pairwise dot products.
pub fn matmul_abt(a: &[f32], m: usize, k: usize, b: &[f32], n: usize) -> Vec<f32> {
    matmul(
        MatRef::from_row_major_slice(a, m, k),
        MatRef::from_row_major_slice(b, n, k).transpose(),
    )
}

named_enum! {
    /// Where local features are L2-normalised around pooling. Whatever the mode, the final
    /// descriptor is L2-normalised too, so `AfterPool` and `None` give the same output; both
    /// are kept because they are DVGB's option names.
    #[derive(Default)]
    L2Mode("L2 mode") {
        /// Normalise each local C-dim feature (over channels) before pooling.
        #[default]
        BeforePool = "before_pool",
        /// Normalise the pooled vector.
        AfterPool = "after_pool",
        /// No normalisation around the pooling.
        None = "none",
    }
}

/// A ready-to-use aggregator; stored as JSON inside the descriptor database (`kind` names
/// the variant, the head's own fields follow).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Aggregator {
    /// Generalised mean pooling, optionally followed by a trained FC layer.
    Gem(Gem),
    /// Max pooling.
    Mac(Mac),
    /// Average (sum) pooling.
    Spoc(Spoc),
    /// Regional max pooling over 3 scales.
    Rmac(Rmac),
    /// NetVLAD with fitted clusters.
    Netvlad(NetVlad),
    /// NetVLAD reweighted by a contextual mask (CRN).
    Crn(Crn),
    /// The residual retrieval module (RRM).
    Rrm(Rrm),
    /// Conv-AP (GSV-Cities): 1×1 convolution, adaptive average pooling.
    Convap(ConvAp),
    /// MixVPR: feature mixers over each channel's locations, channel and row projections.
    Mixvpr(MixVpr),
    /// SALAD: optimal-transport assignment to clusters with a dust bin, and a global token.
    Salad(Salad),
    /// BoQ: learned queries cross-attending to the encoded map tokens.
    Boq(Boq),
}

/// `$body` with `$h` bound to the head inside whichever variant `$agg` is: the one list of
/// variants every method of [`Aggregator`] goes through.
macro_rules! each_head {
    ($agg:expr, $h:ident => $body:expr) => {
        match $agg {
            Aggregator::Gem($h) => $body,
            Aggregator::Mac($h) => $body,
            Aggregator::Spoc($h) => $body,
            Aggregator::Rmac($h) => $body,
            Aggregator::Netvlad($h) => $body,
            Aggregator::Crn($h) => $body,
            Aggregator::Rrm($h) => $body,
            Aggregator::Convap($h) => $body,
            Aggregator::Mixvpr($h) => $body,
            Aggregator::Salad($h) => $body,
            Aggregator::Boq($h) => $body,
        }
    };
}

/// Checks that a map has locations and channels and that its data has the stated size.
pub fn check_map(map: &FeatureMap) -> Result<()> {
    ensure!(
        map.channels > 0 && map.locations() > 0,
        "feature map is empty ({}×{}×{}): nothing to aggregate",
        map.channels,
        map.height,
        map.width
    );
    ensure!(
        map.data.len() == map.channels * map.locations(),
        "feature map has {} values, expected {}×{}×{}",
        map.data.len(),
        map.channels,
        map.height,
        map.width
    );
    Ok(())
}

impl Aggregator {
    /// The head inside.
    pub fn head(&self) -> &dyn Head {
        each_head!(self, h => h)
    }

    /// The head inside, mutably.
    pub fn head_mut(&mut self) -> &mut dyn Head {
        each_head!(self, h => h)
    }

    /// The L2-normalised global descriptor of `map`; fails on an empty or inconsistent
    /// map, or one whose channels differ from what the head's weights fix.
    pub fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        check_map(map)?;
        self.head().aggregate(map)
    }

    /// Which method this is.
    pub fn kind(&self) -> AggregatorKind {
        self.head().kind()
    }

    /// The channel count its weights fix, if any (pooling without FC takes any).
    pub fn channels(&self) -> Option<usize> {
        self.head().channels()
    }

    /// Descriptor length for maps with `channels` channels (NetVLAD: its own K·C).
    pub fn output_dim(&self, channels: usize) -> usize {
        self.head().output_dim(channels)
    }

    /// The head's cost on a `channels`×`height`×`width` map.
    pub fn cost(&self, channels: usize, height: usize, width: usize) -> HeadCost {
        self.head().cost(channels, height, width)
    }

    /// A short label for logs and metrics, e.g. `gem(p=3,l2=before_pool)`.
    pub fn label(&self) -> String {
        self.head().label()
    }

    /// Whether it has parameters to train.
    pub fn is_trainable(&self) -> bool {
        !self.head().params().is_empty()
    }

    /// Refuses a head without parameters to train.
    pub fn check_trainable(&self) -> Result<()> {
        ensure!(
            self.is_trainable(),
            "{} has no parameters to train: train one of {}",
            self.label(),
            AggregatorKind::TRAINABLE
                .iter()
                .map(|k| k.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
        Ok(())
    }
}

impl Layer for Aggregator {
    fn label(&self) -> String {
        self.head().label()
    }

    fn params(&self) -> Vec<Param<'_>> {
        self.head().params()
    }

    fn params_mut(&mut self) -> Vec<&mut [f32]> {
        self.head_mut().params_mut()
    }

    fn forward_batch(&self, x: &Array) -> Result<Array> {
        self.head().forward_batch(x)
    }

    #[cfg(feature = "train")]
    fn graph(
        &self,
        vars: &crate::trainable::graph::Vars,
        x: &candle_core::Tensor,
    ) -> Result<candle_core::Tensor> {
        self.head().graph(vars, x)
    }
}

#[cfg(test)]
impl Aggregator {
    /// Heads of `kind` on `channels`-channel maps for the tests every head gets (every
    /// trainable kind must give one: a kind missing here does not compile).
    pub(crate) fn examples(kind: AggregatorKind, channels: usize) -> Vec<Aggregator> {
        let l2 = L2Mode::BeforePool;
        match kind {
            AggregatorKind::Gem => Gem::examples(channels)
                .into_iter()
                .map(Aggregator::Gem)
                .collect(),
            AggregatorKind::Mac => vec![Aggregator::Mac(Mac { l2 })],
            AggregatorKind::Spoc => vec![Aggregator::Spoc(Spoc { l2 })],
            AggregatorKind::Rmac => vec![Aggregator::Rmac(Rmac { l2 })],
            AggregatorKind::Netvlad => vec![Aggregator::Netvlad(NetVlad::example(channels))],
            AggregatorKind::Crn => vec![Aggregator::Crn(Crn::example(channels))],
            AggregatorKind::Rrm => vec![Aggregator::Rrm(Rrm::example(channels))],
            AggregatorKind::Convap => vec![Aggregator::Convap(ConvAp::example(channels))],
            AggregatorKind::Mixvpr => vec![Aggregator::Mixvpr(MixVpr::example(channels))],
            AggregatorKind::Salad => vec![
                Aggregator::Salad(Salad::example(channels)),
                Aggregator::Salad(Salad::example_megaloc(channels)),
            ],
            AggregatorKind::Boq => vec![Aggregator::Boq(Boq::example(channels))],
        }
    }
}

named_enum! {
    /// Which aggregation method the user asks for.
    AggregatorKind("aggregator") {
        /// GeM pooling.
        Gem = "gem",
        /// Max pooling.
        Mac = "mac",
        /// Average pooling.
        Spoc = "spoc",
        /// Regional max pooling.
        Rmac = "rmac",
        /// NetVLAD (needs training maps).
        Netvlad = "netvlad",
        /// CRN: NetVLAD with a contextual reweighting mask (needs training maps).
        Crn = "crn",
        /// RRM: pooling, LayerNorm and a residual MLP (needs a map for its size).
        Rrm = "rrm",
        /// Conv-AP: a 1×1 convolution and adaptive average pooling (needs a map for its
        /// channels).
        Convap = "convap",
        /// MixVPR: feature mixers, channel and row projections (needs a map for its size;
        /// fixed to that map size).
        Mixvpr = "mixvpr",
        /// SALAD: Sinkhorn assignment to --clusters with a dust bin, plus a global token (the
        /// map's mean; needs a map for its channels).
        Salad = "salad",
        /// BoQ: a 3×3 projection, Transformer-encoded tokens and learned queries
        /// cross-attending to them (any map size; needs a map for its channels).
        Boq = "boq",
    }
}

impl AggregatorKind {
    /// The methods with parameters to train.
    pub const TRAINABLE: &'static [AggregatorKind] = &[
        AggregatorKind::Gem,
        AggregatorKind::Netvlad,
        AggregatorKind::Crn,
        AggregatorKind::Rrm,
        AggregatorKind::Convap,
        AggregatorKind::Mixvpr,
        AggregatorKind::Salad,
        AggregatorKind::Boq,
    ];
}

#[cfg(test)]
mod tests;
