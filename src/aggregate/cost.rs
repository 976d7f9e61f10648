//! What a head costs: its parameters (as PyTorch's `parameters()` counts them) and its
//! FLOPs on a C×H×W map, counted as the backbone's are (2 per multiply-add of its matrix
//! products and convolutions; element-wise work and pooling are left out).

use serde::Serialize;

use super::crn::pool_matrix;
use super::Aggregator;

/// A head's size and work per image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct HeadCost {
    /// Parameters (frozen ones included).
    pub params: usize,
    /// FLOPs for one map.
    pub flops: u64,
}

impl Aggregator {
    /// The head's cost on a `channels`×`height`×`width` map.
    pub fn cost(&self, channels: usize, height: usize, width: usize) -> HeadCost {
        let l = (height * width) as u64;
        let c = channels as u64;
        let (params, macs) = match self {
            Aggregator::Gem { fc, .. } => match fc {
                Some(fc) => (
                    1 + fc.weight.len() + fc.bias.len(),
                    (fc.in_dim * fc.out_dim) as u64,
                ),
                None => (1, 0),
            },
            Aggregator::Mac { .. } | Aggregator::Spoc { .. } | Aggregator::Rmac { .. } => (0, 0),
            // Assignment logits and residual sums: two L×C by C×K products.
            Aggregator::Netvlad(v) => (2 * v.centroids.len(), 2 * l * c * v.clusters as u64),
            Aggregator::Crn(crn) => {
                let (ph, _) = pool_matrix(height);
                let (pw, _) = pool_matrix(width);
                let small = (ph * pw) as u64;
                let filters: u64 = crn
                    .filters
                    .iter()
                    .chain(std::iter::once(&crn.fusion))
                    .map(|f| (f.in_channels * f.out_channels * f.kernel * f.kernel) as u64)
                    .sum();
                let vlad = 2 * l * c * crn.vlad.clusters as u64;
                (crn.parameter_count(), vlad + small * filters)
            }
            Aggregator::Rrm(r) => (r.parameter_count(), 2 * (r.channels() as u64).pow(2)),
        };
        HeadCost {
            params,
            flops: 2 * macs,
        }
    }
}
