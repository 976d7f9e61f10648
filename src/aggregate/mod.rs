//! Aggregation: a backbone feature map (C×H×W local features) → one global descriptor.
//!
//! The methods follow the deep visual geo-localization benchmark (DVGB): GeM, MAC, SPoC,
//! R-MAC ([`pooling`]), NetVLAD ([`netvlad`], fitted with [`kmeans`]), CRN ([`crn`]), RRM
//! ([`rrm`]) and PCA post-processing ([`pca`]). Every aggregator's output is L2-normalised, since the
//! index searches unit vectors.

pub mod cost;
pub mod crn;
pub mod fc;
pub mod kmeans;
pub mod netvlad;
pub mod packed;
pub mod pca;
pub mod pooling;
pub mod rrm;

use anyhow::{ensure, Result};
use faer::linalg::matmul::matmul as faer_matmul;
use faer::{Accum, MatMut, MatRef};
use serde::{Deserialize, Serialize};

use crate::model::FeatureMap;
pub use cost::HeadCost;
pub use crn::Crn;
pub use fc::Linear;
pub use netvlad::{sample_local_features, NetVlad, DEFAULT_ASSIGNMENT_SCALE};
pub use pca::Pca;
pub use rrm::Rrm;

/// Floor on a norm before dividing, as `torch.nn.functional.normalize` does.
pub const NORM_EPS: f32 = 1e-12;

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

/// A ready-to-use aggregator; stored as JSON inside the descriptor database.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Aggregator {
    /// Generalised mean pooling with exponent `p`, optionally followed by a trained FC layer.
    Gem {
        /// The GeM exponent (3 in DVGB; trainable).
        p: f32,
        /// Normalisation around the pooling.
        l2: L2Mode,
        /// DVGB's `--fc_output_dim` layer (Linear + L2), when trained or imported with one.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        fc: Option<Linear>,
    },
    /// Max pooling.
    Mac {
        /// Normalisation around the pooling.
        l2: L2Mode,
    },
    /// Average (sum) pooling.
    Spoc {
        /// Normalisation around the pooling.
        l2: L2Mode,
    },
    /// Regional max pooling over 3 scales.
    Rmac {
        /// Normalisation around the pooling.
        l2: L2Mode,
    },
    /// NetVLAD with fitted clusters.
    Netvlad(NetVlad),
    /// NetVLAD reweighted by a contextual mask (CRN).
    Crn(Crn),
    /// The residual retrieval module (RRM).
    Rrm(Rrm),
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
    /// The L2-normalised global descriptor of `map`; fails on an empty or inconsistent
    /// map, or one whose channels differ from what NetVLAD was fitted on.
    pub fn aggregate(&self, map: &FeatureMap) -> Result<Vec<f32>> {
        check_map(map)?;
        Ok(match self {
            Aggregator::Gem { p, l2, fc } => {
                if let Some(fc) = fc {
                    fc.check(map.channels)?;
                }
                pooling::gem_traced(map, *p, *l2, fc.as_ref()).out
            }
            Aggregator::Mac { l2 } => pooling::mac(map, *l2),
            Aggregator::Spoc { l2 } => pooling::spoc(map, *l2),
            Aggregator::Rmac { l2 } => pooling::rmac(map, *l2),
            Aggregator::Netvlad(vlad) => vlad.forward(map)?,
            Aggregator::Crn(crn) => crn.forward(map)?,
            Aggregator::Rrm(rrm) => rrm.forward(map)?,
        })
    }

    /// Which method this is.
    pub fn kind(&self) -> AggregatorKind {
        match self {
            Aggregator::Gem { .. } => AggregatorKind::Gem,
            Aggregator::Mac { .. } => AggregatorKind::Mac,
            Aggregator::Spoc { .. } => AggregatorKind::Spoc,
            Aggregator::Rmac { .. } => AggregatorKind::Rmac,
            Aggregator::Netvlad(_) => AggregatorKind::Netvlad,
            Aggregator::Crn(_) => AggregatorKind::Crn,
            Aggregator::Rrm(_) => AggregatorKind::Rrm,
        }
    }

    /// The channel count its weights fix, if any (pooling without FC takes any).
    pub fn channels(&self) -> Option<usize> {
        match self {
            Aggregator::Netvlad(vlad) => Some(vlad.channels),
            Aggregator::Crn(crn) => Some(crn.vlad.channels),
            Aggregator::Rrm(rrm) => Some(rrm.channels()),
            Aggregator::Gem { fc: Some(fc), .. } => Some(fc.in_dim),
            _ => None,
        }
    }

    /// Descriptor length for maps with `channels` channels (NetVLAD: its own K·C).
    pub fn output_dim(&self, channels: usize) -> usize {
        match self {
            Aggregator::Netvlad(vlad) => vlad.clusters * vlad.channels,
            Aggregator::Crn(crn) => crn.vlad.clusters * crn.vlad.channels,
            Aggregator::Rrm(rrm) => rrm.channels(),
            Aggregator::Gem { fc: Some(fc), .. } => fc.out_dim,
            _ => channels,
        }
    }

    /// A short description for logs and metrics, e.g. `gem(p=3,l2=before_pool)`.
    pub fn name(&self) -> String {
        match self {
            Aggregator::Gem { p, l2, fc: None } => format!("gem(p={p},l2={l2})"),
            Aggregator::Gem {
                p,
                l2,
                fc: Some(fc),
            } => format!("gem(p={p},l2={l2},fc={})", fc.out_dim),
            Aggregator::Mac { l2 } => format!("mac(l2={l2})"),
            Aggregator::Spoc { l2 } => format!("spoc(l2={l2})"),
            Aggregator::Rmac { l2 } => format!("rmac(l2={l2})"),
            Aggregator::Netvlad(vlad) => format!("netvlad(k={})", vlad.clusters),
            Aggregator::Crn(crn) => format!("crn(k={})", crn.vlad.clusters),
            Aggregator::Rrm(_) => "rrm".into(),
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
    }
}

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
    /// A trained or imported head: [`build`](Self::build) returns it as it is.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub trained: Option<Aggregator>,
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
                AggregatorKind::Netvlad | AggregatorKind::Crn | AggregatorKind::Rrm
            )
    }

    /// Builds the aggregator; `training_maps` are database feature maps (only read for
    /// NetVLAD, which must get at least one, all with the same channel count).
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
                Aggregator::Gem { p, l2, fc: None }
            }
            AggregatorKind::Mac => Aggregator::Mac { l2 },
            AggregatorKind::Spoc => Aggregator::Spoc { l2 },
            AggregatorKind::Rmac => Aggregator::Rmac { l2 },
            AggregatorKind::Netvlad => Aggregator::Netvlad(self.fit_netvlad(training_maps)?),
            AggregatorKind::Crn => {
                Aggregator::Crn(Crn::new(self.fit_netvlad(training_maps)?, self.seed))
            }
            AggregatorKind::Rrm => {
                let Some(map) = training_maps.first() else {
                    anyhow::bail!("RRM needs a feature map for its channel count")
                };
                Aggregator::Rrm(Rrm::new(map.channels, self.seed)?)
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

#[cfg(test)]
mod tests {
    use super::pooling::tests::random_map;
    use super::*;

    fn err_of<T: std::fmt::Debug>(r: Result<T>) -> String {
        format!("{:#}", r.unwrap_err())
    }

    fn spec(kind: AggregatorKind) -> AggregatorSpec {
        let (clusters, sample_size) = (2, 20);
        AggregatorSpec {
            kind,
            clusters,
            sample_size,
            ..Default::default()
        }
    }

    #[test]
    fn l2_normalize_and_names() {
        let (mut v, mut z) = ([3.0, 4.0], [0.0; 3]);
        l2_normalize(&mut v);
        l2_normalize(&mut z);
        assert_eq!((v, z), ([0.6, 0.8], [0.0; 3]));
        assert_eq!("after_pool".parse::<L2Mode>().unwrap(), L2Mode::AfterPool);
        let e = "after".parse::<L2Mode>().unwrap_err().to_string();
        assert!(
            e.contains("'after'") && e.contains("before_pool, after_pool, none"),
            "{e}"
        );
        assert_eq!("rmac".parse::<AggregatorKind>(), Ok(AggregatorKind::Rmac));
        let e = "vlad".parse::<AggregatorKind>().unwrap_err().to_string();
        assert!(
            e.contains("'vlad'") && e.contains("gem, mac, spoc, rmac, netvlad"),
            "{e}"
        );
    }

    #[test]
    fn aggregator_json_is_tagged_and_round_trips() {
        let a = spec(AggregatorKind::Gem).build(&[]).unwrap();
        let json = serde_json::to_string(&a).unwrap();
        assert_eq!(json, r#"{"kind":"gem","p":3.0,"l2":"before_pool"}"#);
        assert_eq!(serde_json::from_str::<Aggregator>(&json).unwrap(), a);
        assert_eq!(a.name(), "gem(p=3,l2=before_pool)");
        let maps: Vec<_> = (0..3).map(|s| random_map(4, 3, 3, s)).collect();
        assert!(spec(AggregatorKind::Netvlad).needs_training());
        let v = spec(AggregatorKind::Netvlad).build(&maps).unwrap();
        let json = serde_json::to_string(&v).unwrap();
        assert!(json.starts_with(r#"{"kind":"netvlad","#), "{json}");
        assert_eq!(serde_json::from_str::<Aggregator>(&json).unwrap(), v);
        assert_eq!((v.name().as_str(), v.output_dim(4)), ("netvlad(k=2)", 8));
        assert_eq!(v.aggregate(&maps[0]).unwrap().len(), 8);
    }

    #[test]
    fn every_pooling_outputs_a_unit_vector_of_output_dim() {
        let map = random_map(6, 3, 5, 9);
        for kind in ["gem", "mac", "spoc", "rmac"] {
            for &l2 in L2Mode::ALL {
                let s = AggregatorSpec {
                    l2,
                    ..spec(kind.parse().unwrap())
                };
                assert!(!s.needs_training());
                let a = s.build(&[]).unwrap();
                let v = a.aggregate(&map).unwrap();
                assert_eq!(v.len(), a.output_dim(6));
                let norm: f32 = v.iter().map(|x| x * x).sum::<f32>().sqrt();
                assert!((norm - 1.0).abs() < 1e-5, "{}: {norm}", a.name());
            }
        }
    }

    #[test]
    fn error_paths_name_their_cause() {
        let gem = |gem_p| {
            AggregatorSpec {
                gem_p,
                ..spec(AggregatorKind::Gem)
            }
            .build(&[])
        };
        assert!(err_of(gem(0.0)).contains("GeM p must be finite and > 0, got 0"));
        assert!(err_of(gem(f32::NAN)).contains("GeM p"));
        let vlad = spec(AggregatorKind::Netvlad);
        assert!(err_of(vlad.build(&[])).contains("training feature maps"));
        let zero = AggregatorSpec {
            clusters: 0,
            ..vlad.clone()
        };
        assert!(err_of(zero.build(&[random_map(2, 2, 2, 1)])).contains("clusters >= 1"));
        let mixed = [random_map(2, 2, 2, 1), random_map(3, 2, 2, 1)];
        assert!(err_of(vlad.build(&mixed)).contains("disagree on channels: 3 vs 2"));
        let empty = FeatureMap::new(2, 0, 3, vec![]).unwrap();
        assert!(err_of(vlad.build(std::slice::from_ref(&empty))).contains("empty"));
        let mac = Aggregator::Mac { l2: L2Mode::None };
        assert!(err_of(mac.aggregate(&empty)).contains("empty"));
        let bad = FeatureMap {
            data: vec![0.0; 3],
            ..random_map(2, 2, 2, 0)
        };
        assert!(err_of(mac.aggregate(&bad)).contains("has 3 values, expected 2×2×2"));
        let fitted = vlad.build(&[random_map(2, 4, 4, 1)]).unwrap();
        let e = err_of(fitted.aggregate(&random_map(3, 4, 4, 1)));
        assert!(e.contains("3 channels but NetVLAD was fitted on 2"), "{e}");
    }
}
