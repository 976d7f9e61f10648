//! What `vgloc models build` prints after building a transformer backbone (ViT, TimeSformer,
//! CCT): its parameters and FLOPs beside the published figures.

use crate::model::info::model_info;
use crate::model::{zoo, ModelCard};
use anyhow::Result;
use std::io::Write;
use std::path::Path;

/// A published cost: parameters with the classifier head (millions), the head's parameters
/// (not in our graphs), multiply-adds (billions, what the papers and fvcore call "FLOPs")
/// and what they were measured on.
struct Published {
    params_m: f64,
    head: usize,
    gmacs: f64,
    on: &'static str,
}

fn published(card: &ModelCard) -> Option<Published> {
    let side = card.preprocess.height;
    if side != card.preprocess.width || !(side == 224 || side == 384 && card.name == "cct-14-7x2") {
        return None;
    }
    Some(match card.name.as_str() {
        "vit-b16" => Published {
            params_m: 86.6,
            head: zoo::vit::HEAD_PARAMS,
            gmacs: 17.6,
            on: "one 224×224 image (Dosovitskiy et al.; timm)",
        },
        "timesformer-b16" => Published {
            params_m: 121.4,
            head: zoo::timesformer::HEAD_PARAMS,
            gmacs: 590.0 / 3.0,
            on: "one 8×224×224 clip (0.59 TFLOPs for 3 views, Bertasius et al.)",
        },
        "cct-14-7x2" if side == 384 => Published {
            params_m: 22.51,
            head: zoo::cct::HEAD_PARAMS,
            gmacs: 18.63,
            on: "one 384×384 image (Hassani et al.)",
        },
        "cct-14-7x2" => Published {
            params_m: 22.36,
            head: zoo::cct::HEAD_PARAMS,
            gmacs: 5.53,
            on: "one 224×224 image (Hassani et al.)",
        },
        _ => return None,
    })
}

/// Prints the parameters and FLOPs of the model just written at `path`, and the published
/// figures when `published_geometry` (all blocks, the published width).
pub fn report_cost(out: &mut impl Write, path: &Path, published_geometry: bool) -> Result<()> {
    let Some(card) = ModelCard::load_for(path)? else {
        return Ok(());
    };
    let info = model_info(path, None)?;
    let m = |n: f64| n / 1e6;
    let unit = match card.transformer.and_then(|t| t.clip_frames()) {
        Some(f) => format!("clip of {f} frames"),
        None => "frame".into(),
    };
    writeln!(
        out,
        "params: {:.2} M in the graph; FLOPs: {:.2} G per {unit} ({:.2} G multiply-adds) at {}×{}",
        m(info.params as f64),
        info.flops as f64 / 1e9,
        info.flops as f64 / 2e9,
        card.preprocess.height,
        card.preprocess.width
    )?;
    if let Some(p) = published(&card).filter(|_| published_geometry) {
        let with_head = info.params as f64 + p.head as f64;
        writeln!(
            out,
            "published: {:.2} M parameters with the classifier head (ours + its {:.2} M = {:.2} M, {:+.2} %), {:.2} G multiply-adds for {}",
            p.params_m,
            m(p.head as f64),
            m(with_head),
            (m(with_head) / p.params_m - 1.0) * 100.0,
            p.gmacs,
            p.on
        )?;
    }
    Ok(())
}
