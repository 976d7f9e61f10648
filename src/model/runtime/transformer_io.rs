//! The shapes of transformer backbones ([`crate::model::TransformerSpec`]) on either runtime:
//! the input of a run of frames (`N×3×H×W`, or `N×F×3×H×W` clips of a whole-clip model) and
//! per-frame tokens (`N×T×D`) handed on as `D×1×T` feature maps.

use super::{check_output_shape, split_outputs, BackboneOutput};
use crate::model::transformer::run_shape;
use crate::model::{FeatureMap, ModelCard, TransformerOutput};
use anyhow::{bail, Result};

/// Input shape and number of outputs of a run of `batch` frames with `card`.
pub(crate) fn input_shape(card: &ModelCard, batch: usize) -> Result<(Vec<usize>, usize)> {
    let p = &card.preprocess;
    run_shape(card.transformer.as_ref(), batch, p.height, p.width)
}

/// Frames of the smallest run the model takes (F for a whole-clip model, else 1).
pub(crate) fn min_batch(card: &ModelCard) -> usize {
    card.transformer.and_then(|t| t.clip_frames()).unwrap_or(1)
}

fn is_tokens(card: &ModelCard) -> bool {
    matches!(card.transformer, Some(t) if t.output == TransformerOutput::FrameTokens)
}

/// [`check_output_shape`] for `outputs` outputs, or for a tokens model a fixed `N×T×D`.
pub(crate) fn check_output(card: &ModelCard, dims: &[Option<usize>], outputs: usize) -> Result<()> {
    if !is_tokens(card) {
        return check_output_shape(dims, outputs, card.output);
    }
    if dims.len() != 3
        || dims[0] != Some(outputs)
        || dims.iter().any(|d| matches!(d, None | Some(0)))
    {
        let shown: Vec<String> = dims
            .iter()
            .map(|d| d.map_or("?".into(), |v| v.to_string()))
            .collect();
        bail!(
            "output shape [{}] does not fit: expected N×T×D tokens (the sidecar's clip.output) for a batch of {outputs}",
            shown.join(",")
        );
    }
    Ok(())
}

/// [`split_outputs`], or for a tokens model one `D×1×T` feature map per frame.
pub(crate) fn split(
    card: &ModelCard,
    shape: &[usize],
    data: &[f32],
    outputs: usize,
) -> Result<Vec<BackboneOutput>> {
    if !is_tokens(card) {
        return split_outputs(shape, data, outputs, card.output);
    }
    let dims: Vec<Option<usize>> = shape.iter().map(|&d| Some(d)).collect();
    check_output(card, &dims, outputs)?;
    if data.iter().any(|v| !v.is_finite()) {
        bail!("model produced non-finite values (NaN or inf)");
    }
    let (t, d) = (shape[1], shape[2]);
    Ok(data
        .chunks(t * d)
        .map(|frame| {
            let mut map = vec![0f32; t * d];
            for (i, token) in frame.chunks(d).enumerate() {
                for (c, v) in token.iter().enumerate() {
                    map[c * t + i] = *v;
                }
            }
            BackboneOutput::FeatureMap(FeatureMap {
                channels: d,
                height: 1,
                width: t,
                data: map,
                token: None,
            })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::TransformerSpec;

    #[test]
    fn tokens_become_channel_major_maps_and_bad_shapes_are_named() {
        let mut card = crate::model::ModelCard::parse(
            r#"{"name":"t","preprocess":{"height":8,"width":8,"mean":[0,0,0],"std":[1,1,1]}}"#,
        )
        .unwrap();
        card.transformer = Some(TransformerSpec::frame_tokens(2));
        // 2 frames × 2 tokens × 3 dims.
        let data: Vec<f32> = (0..12).map(|v| v as f32).collect();
        let out = split(&card, &[2, 2, 3], &data, 2).unwrap();
        let BackboneOutput::FeatureMap(m) = &out[1] else {
            panic!("{out:?}")
        };
        assert_eq!((m.channels, m.height, m.width), (3, 1, 2));
        assert_eq!(m.local(1), vec![9.0, 10.0, 11.0]);
        let e = split(&card, &[2, 6], &data, 2).unwrap_err().to_string();
        assert!(e.contains("N×T×D"), "{e}");
        assert_eq!(min_batch(&card), 1);
        card.transformer = Some(TransformerSpec::whole_clip(4));
        assert_eq!(min_batch(&card), 4);
        assert_eq!(input_shape(&card, 8).unwrap().0, vec![2, 4, 3, 8, 8]);
    }
}
