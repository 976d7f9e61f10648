//! The multi-similarity loss (Wang et al., CVPR 2019) as pytorch-metric-learning's
//! `MultiSimilarityLoss(alpha=1, beta=50, base=0)` after its miner ([`crate::train::pairs`]),
//! on the batch's cosine similarities S (descriptors L2-normalised): the loss of anchor i is
//! `1/α · log(1 + Σ_p e^{−α(S_ip − base)}) + 1/β · log(1 + Σ_n e^{β(S_in − base)})` over
//! its mined pairs, averaged over every anchor of the batch (those without pairs add 0).

use anyhow::{ensure, Result};
use candle_core::{Device, Tensor};

#[cfg(test)]
use crate::train::pairs::Pair;
use crate::train::pairs::{mine, Mined, MultiSimilarity, PairLabels};
use crate::trainable::graph::ops::l2_normalize;

/// `log(1 + Σ_j mask_ij · e^{z_ij})` per row of `z` (n×n), the pairs outside the mask left
/// out (as pytorch-metric-learning's logsumexp with a zero column and masked entries).
fn masked_log1p_sum_exp(z: &Tensor, mask: &[f32]) -> Result<Tensor> {
    let n = z.dim(0)?;
    let zv: Vec<f32> = z.flatten_all()?.to_vec1()?;
    // Each row's largest kept value or 0 (the 1 inside the log), held constant.
    let top: Vec<f32> = (0..n)
        .map(|i| {
            (0..n)
                .filter(|&j| mask[i * n + j] > 0.0)
                .map(|j| zv[i * n + j])
                .fold(0.0f32, f32::max)
        })
        .collect();
    let m = Tensor::from_slice(mask, (n, n), &Device::Cpu)?;
    // Left-out entries become −10⁴ below their row's top: e^{…} is exactly 0 there.
    let off: Vec<f32> = mask.iter().map(|&k| (k - 1.0) * 1e4).collect();
    let off = Tensor::from_vec(off, (n, n), &Device::Cpu)?;
    let top = Tensor::from_vec(top, (n, 1), &Device::Cpu)?;
    let kept = (z * &m)?.add(&off)?.broadcast_sub(&top)?.exp()?.sum(1)?;
    let top = top.squeeze(1)?;
    Ok((top.neg()?.exp()? + kept)?.log()?.add(&top)?)
}

/// The mean multi-similarity loss of descriptors `desc` (n×D) over `labels`' pairs, and
/// the pairs the miner kept. No more than one positive and one negative pair is no loss
/// (as pytorch-metric-learning: a zero that still belongs to the graph).
pub fn multi_similarity(
    desc: &Tensor,
    labels: &PairLabels,
    ms: &MultiSimilarity,
) -> Result<(Tensor, Mined)> {
    let n = desc.dim(0)?;
    ensure!(
        labels.len() == n,
        "{} pair labels for {n} descriptors",
        labels.len()
    );
    let x = l2_normalize(desc, 1)?;
    let s = x.matmul(&x.t()?)?;
    let mined = mine(&s.flatten_all()?.to_vec1()?, labels, ms.epsilon);
    if mined.positives.len() <= 1 && mined.negatives.len() <= 1 {
        return Ok((desc.sum_all()?.affine(0.0, 0.0)?, mined));
    }
    let mask = |pairs: &[(usize, usize)]| {
        let mut m = vec![0.0f32; n * n];
        pairs.iter().for_each(|&(i, j)| m[i * n + j] = 1.0);
        m
    };
    let (a, b, base) = (f64::from(ms.alpha), f64::from(ms.beta), f64::from(ms.base));
    let pos = masked_log1p_sum_exp(&s.affine(-a, a * base)?, &mask(&mined.positives))?;
    let neg = masked_log1p_sum_exp(&s.affine(b, -b * base)?, &mask(&mined.negatives))?;
    let per_anchor = (pos.affine(1.0 / a, 0.0)? + neg.affine(1.0 / b, 0.0)?)?;
    Ok((per_anchor.mean(0)?, mined))
}

#[cfg(test)]
mod tests {
    use super::*;
    use base64::Engine;
    use candle_core::Var;
    use serde_json::Value;

    fn tensor(v: &Value) -> (Vec<usize>, Vec<f32>) {
        let shape = (v["shape"].as_array().unwrap().iter())
            .map(|d| d.as_u64().unwrap() as usize)
            .collect();
        let bytes = base64::engine::general_purpose::STANDARD
            .decode(v["f32le"].as_str().unwrap())
            .unwrap();
        let data = (bytes.chunks_exact(4))
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect();
        (shape, data)
    }

    fn pairs(v: &Value, a: &str, b: &str) -> Vec<(usize, usize)> {
        let list = |k: &str| -> Vec<usize> {
            (v[k].as_array().unwrap().iter())
                .map(|x| x.as_u64().unwrap() as usize)
                .collect()
        };
        let mut out: Vec<_> = list(a).into_iter().zip(list(b)).collect();
        out.sort_unstable();
        out
    }

    /// pytorch-metric-learning's loss and miner on the fixture `bench/parity/heads.py`
    /// wrote (P 4 places × K 3, D 8): the same mined pairs, loss and gradient.
    #[test]
    fn equals_pytorch_metric_learning_with_and_without_the_miner() {
        let path = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/parity/multi_similarity.json"
        );
        let f: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
        let (shape, emb) = tensor(&f["embeddings"]);
        let classes: Vec<usize> = (f["labels"].as_array().unwrap().iter())
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        let labels = PairLabels::of_classes(&classes);
        for (key, epsilon) in [("with_miner", Some(0.1)), ("without_miner", None)] {
            let want = &f[key];
            let x = Var::from_slice(&emb, (shape[0], shape[1]), &Device::Cpu).unwrap();
            let ms = MultiSimilarity {
                epsilon,
                ..MultiSimilarity::default()
            };
            let (loss, mined) = multi_similarity(x.as_tensor(), &labels, &ms).unwrap();
            let got = loss.to_scalar::<f32>().unwrap();
            let expected = want["loss"].as_f64().unwrap() as f32;
            assert!(
                (got - expected).abs() < 1e-5,
                "{key}: loss {got} vs {expected}"
            );
            let grad = loss.backward().unwrap();
            let g = grad
                .get(&x)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let (_, gw) = tensor(&want["grad"]);
            let err = g
                .iter()
                .zip(&gw)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f32::max);
            assert!(err < 1e-5, "{key}: gradient off by {err}");
            if epsilon.is_some() {
                let p = &want["pairs"];
                assert_eq!(mined.positives, pairs(p, "a1", "p"));
                assert_eq!(mined.negatives, pairs(p, "a2", "n"));
                assert_eq!(mined.positives.len() as u64, p["num_pos"].as_u64().unwrap());
            } else {
                assert_eq!((mined.positives.len(), mined.negatives.len()), (24, 108));
            }
        }
    }

    #[test]
    fn one_pair_of_each_is_no_loss_and_ignored_pairs_are_left_out() {
        // Place 0 holds images 0 and 2, place 1 image 1: S01 = 0.6, S02 = 0.8, S12 = 0.96.
        let x = Var::from_slice(&[1.0f32, 0.0, 0.6, 0.8, 0.8, 0.6], (3, 2), &Device::Cpu).unwrap();
        let labels = PairLabels::of_classes(&[0, 1, 0]);
        // The miner keeps (2, 0) and (2, 1) only: one pair of each is no loss.
        let (loss, mined) =
            multi_similarity(x.as_tensor(), &labels, &MultiSimilarity::default()).unwrap();
        assert_eq!(
            (mined.positives, mined.negatives),
            (vec![(2, 0)], vec![(2, 1)])
        );
        assert_eq!(loss.to_scalar::<f32>().unwrap(), 0.0);
        // No gradient reaches the descriptors (the engine reads a missing one as zeros).
        let g = loss.backward().unwrap();
        let size = |g: &Tensor| {
            g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        assert!(g.get(&x).is_none_or(|g| size(g) == 0.0));
        // Without the miner, and with the pair (0, 2) ignored: anchors 0 and 1 have one
        // negative each at S = 0.6, anchor 2 none.
        let only = PairLabels::new(3, |i, j| match (i.min(j), i.max(j)) {
            (0, 1) => Pair::Negative,
            _ => Pair::Ignored,
        });
        let all = MultiSimilarity {
            epsilon: None,
            ..MultiSimilarity::default()
        };
        let (loss, mined) = multi_similarity(x.as_tensor(), &only, &all).unwrap();
        assert_eq!((mined.positives.len(), mined.negatives.len()), (0, 2));
        let want = 2.0 / 3.0 * (1.0 + 30f64.exp()).ln() / 50.0;
        let got = f64::from(loss.to_scalar::<f32>().unwrap());
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    }
}
