//! DVGB's triplet margin loss, `nn.TripletMarginLoss(margin, p=2, reduction="sum")`.

use anyhow::Result;
use candle_core::{Device, Tensor};

use super::TripletSlots;

/// `torch.pairwise_distance`'s ε, added to the difference before the norm.
const PAIRWISE_EPS: f64 = 1e-6;

/// `Σ max(‖q−p+ε‖ − ‖q−n+ε‖ + margin, 0)` over the triplets, rows of `desc` (N×D).
pub fn triplet(desc: &Tensor, triplets: &[TripletSlots], margin: f32) -> Result<Tensor> {
    let column = |j: usize| -> Result<Tensor> {
        let ids: Vec<u32> = triplets.iter().map(|t| t[j] as u32).collect();
        let ids = Tensor::from_vec(ids, triplets.len(), &Device::Cpu)?;
        Ok(desc.index_select(&ids, 0)?)
    };
    let (q, p, n) = (column(0)?, column(1)?, column(2)?);
    let dist = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
        Ok((a - b)?.affine(1.0, PAIRWISE_EPS)?.sqr()?.sum(1)?.sqrt()?)
    };
    let l = (dist(&q, &p)? - dist(&q, &n)?)?.affine(1.0, f64::from(margin))?;
    Ok(l.relu()?.sum_all()?)
}
