//! The DINOv2 backbones of BoQ, SALAD and MegaLoc from their checkpoints: the geometry is
//! read from the tensors under the method's prefix (width from `patch_embed.proj.weight`,
//! blocks from the `blocks.N` present, registers from `register_tokens`, SwiGLU from
//! `mlp.w12`), so ViT-S/B/L/g/14 and the small models of the parity tests import through the
//! same command; the attention heads are not in the tensors: the published count for the
//! published widths, else one per 64 channels (DINOv2's head width), unless given.

use anyhow::{bail, ensure, Result};

use crate::model::pth::StateDict;
use crate::model::zoo::dinov2::{DinoArch, DinoOptions, DinoOutput, DinoSize};
use crate::model::zoo::tblocks::TransformerOptions;
use crate::model::zoo::{self, Arch, BuildOptions, BuiltModel};
use crate::model::FitChoice;

/// How a method runs DINOv2.
#[derive(Debug, Clone, Copy)]
pub struct DinoUse {
    /// Prefix of the backbone's names in the checkpoint.
    pub prefix: &'static str,
    /// The final norm is applied (SALAD, MegaLoc) or skipped (BoQ).
    pub final_norm: bool,
    /// The class token is a second output `cls` (SALAD's and MegaLoc's global token).
    pub class_token: bool,
    /// How an image reaches the input (MegaLoc rounds to multiples of 14).
    pub fit: FitChoice,
}

/// The architecture and overrides of the DINOv2 under `prefix` in `sd`; `heads` overrides
/// the attention heads (small test models).
pub fn geometry(
    sd: &StateDict,
    prefix: &str,
    heads: Option<usize>,
) -> Result<(DinoArch, TransformerOptions)> {
    let key = format!("{prefix}patch_embed.proj.weight");
    let Some(pe) = sd.get(&key) else {
        bail!("the checkpoint has no {key} (DINOv2's patch embedding)");
    };
    ensure!(
        pe.shape.len() == 4 && pe.shape[1..] == [3, 14, 14],
        "{key} has shape {:?}, expected [D, 3, 14, 14] (DINOv2's 14×14 patches)",
        pe.shape
    );
    let dim = pe.shape[0];
    let blocks = (0..)
        .take_while(|i| sd.contains_key(&format!("{prefix}blocks.{i}.norm1.weight")))
        .count();
    ensure!(
        blocks > 0,
        "the checkpoint has no {prefix}blocks.0.norm1.weight"
    );
    let swiglu = sd.contains_key(&format!("{prefix}blocks.0.mlp.w12.weight"));
    let registers = sd.contains_key(&format!("{prefix}register_tokens"));
    let published = [
        DinoSize::Small,
        DinoSize::Base,
        DinoSize::Large,
        DinoSize::Giant,
    ]
    .into_iter()
    .map(|size| DinoArch { size, registers })
    .find(|a| a.encoder().dim == dim && a.swiglu() == swiglu);
    let arch = published.unwrap_or(DinoArch {
        size: if swiglu {
            DinoSize::Giant
        } else {
            DinoSize::Base
        },
        registers,
    });
    let e = arch.encoder();
    let heads = match (heads, published) {
        (Some(h), _) => Some(h),
        (None, Some(_)) => None,
        (None, None) if dim % 64 == 0 => Some(dim / 64),
        (None, None) => bail!(
            "{key} is {dim} wide, not a published DINOv2 width nor a multiple of 64: give the \
             attention heads (--heads)"
        ),
    };
    ensure!(
        blocks <= e.blocks,
        "{prefix} has {blocks} blocks, more than the {} of a DINOv2 this wide",
        e.blocks
    );
    let t = TransformerOptions {
        blocks: (blocks != e.blocks).then_some(blocks),
        width: (dim != e.dim).then_some(dim),
        heads,
        ..Default::default()
    };
    Ok((arch, t))
}

/// Builds the DINOv2 of `weights` (already read as `sd`) as `how` runs it, at `size`.
pub fn backbone(
    sd: &StateDict,
    weights: &std::path::Path,
    how: DinoUse,
    size: (usize, usize),
    heads: Option<usize>,
) -> Result<BuiltModel> {
    let (arch, transformer) = geometry(sd, how.prefix, heads)?;
    let opts = BuildOptions {
        weights: Some(weights.to_path_buf()),
        size: Some(size),
        transformer,
        dinov2: DinoOptions {
            prefix: Some(how.prefix.to_string()),
            output: match how.class_token {
                true => DinoOutput::Both,
                false => DinoOutput::PatchMap,
            },
            skip_final_norm: !how.final_norm,
            fit: how.fit,
        },
        ..Default::default()
    };
    zoo::build(Arch::Dinov2(arch), &opts)
}

#[cfg(test)]
#[path = "import_dinov2_tests.rs"]
mod tests;
