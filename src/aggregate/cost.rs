//! What a head costs: its parameters (as PyTorch's `parameters()` counts them) and its
//! FLOPs on a C×H×W map, counted as the backbone's are (2 per multiply-add of its matrix
//! products and convolutions; element-wise work and pooling are left out). Each head
//! counts its own ([`super::head::Head::cost`]).

use serde::Serialize;

/// A head's size and work per image.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct HeadCost {
    /// Parameters (frozen ones included).
    pub params: usize,
    /// FLOPs for one map.
    pub flops: u64,
}

impl HeadCost {
    /// `params` parameters and `macs` multiply-adds (2 FLOPs each).
    pub fn new(params: usize, macs: u64) -> HeadCost {
        HeadCost {
            params,
            flops: 2 * macs,
        }
    }
}
