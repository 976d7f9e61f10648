//! DINOv2 ViT/14 (Oquab et al. 2024; `facebookresearch/dinov2`, as its hub builds
//! `dinov2_vit{s,b,l,g}14[_reg]`), the backbone of SALAD, MegaLoc and BoQ: 14×14 patches, a
//! class token, learned position embeddings for a 37×37 grid resized to the input
//! ([`super::dinov2_pos`], computed here once and stored as a constant), 4 register tokens
//! in the `_reg` models (after the class token, without position embedding), pre-norm
//! blocks with LayerScale (`x + ls1 ⊙ attn(norm1 x)`, `x + ls2 ⊙ ffn(norm2 x)`), LayerNorm
//! eps 1e-6; a GELU MLP, or for ViT-g SwiGLU (`mlp.w12`, `mlp.w3`).
//!
//! Output ([`DinoOutput`]): the patch tokens as a `N×D×H/14×W/14` feature map, the class
//! token `N×D`, or both (the map as `output`, the class token as a second output `cls`),
//! after the final `norm` unless [`DinoOptions::skip_final_norm`] (BoQ skips it).
//!
//! Weights: DINOv2's state-dict names under an optional prefix (SALAD `backbone.model.`,
//! MegaLoc `backbone.`, BoQ `backbone.dino.`), checked strictly: a missing, extra or
//! mis-shaped tensor under the prefix is an error naming it (`mask_token`, used only in
//! training, is ignored; so are tensors outside the prefix, such as a head's).

pub use super::dinov2_graph::build_dinov2;

use super::tblocks::Encoder;
use crate::model::FitChoice;
use anyhow::{bail, ensure, Result};

/// Patch side.
pub const PATCH: usize = 14;
/// Side of the position grid of the released checkpoints (518 / 14).
pub const GRID: usize = 37;
/// Register tokens of the `_reg` models.
pub const REGISTERS: usize = 4;
/// Name of the class-token output of [`DinoOutput::Both`].
pub const CLS_OUTPUT: &str = "cls";

/// The four published widths.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DinoSize {
    /// ViT-S/14: 384 wide, 12 blocks, 6 heads.
    Small,
    /// ViT-B/14: 768 wide, 12 blocks, 12 heads.
    Base,
    /// ViT-L/14: 1024 wide, 24 blocks, 16 heads.
    Large,
    /// ViT-g/14: 1536 wide, 40 blocks, 24 heads, SwiGLU.
    Giant,
}

/// A DINOv2 architecture: its width and whether it has register tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DinoArch {
    /// Which of the published models.
    pub size: DinoSize,
    /// The `_reg` variant (4 register tokens).
    pub registers: bool,
}

impl DinoArch {
    /// Parses `dinov2-vit{s,b,l,g}14[-reg]` (`None` for any other name), the DINOv2 names of
    /// [`super::ARCHITECTURES`].
    pub fn parse(name: &str) -> Option<Self> {
        let rest = name.strip_prefix("dinov2-vit")?;
        let (rest, registers) = match rest.strip_suffix("-reg") {
            Some(r) => (r, true),
            None => (rest, false),
        };
        let size = match rest {
            "s14" => DinoSize::Small,
            "b14" => DinoSize::Base,
            "l14" => DinoSize::Large,
            "g14" => DinoSize::Giant,
            _ => return None,
        };
        Some(DinoArch { size, registers })
    }

    /// `dinov2-vitb14`, `dinov2-vitb14-reg`, …
    pub fn name(&self) -> String {
        let s = match self.size {
            DinoSize::Small => "s",
            DinoSize::Base => "b",
            DinoSize::Large => "l",
            DinoSize::Giant => "g",
        };
        format!(
            "dinov2-vit{s}14{}",
            if self.registers { "-reg" } else { "" }
        )
    }

    /// The published geometry (`hidden`: 4 × width; SwiGLU narrows it, [`swiglu_hidden`]).
    pub fn encoder(&self) -> Encoder {
        let (dim, heads, blocks) = match self.size {
            DinoSize::Small => (384, 6, 12),
            DinoSize::Base => (768, 12, 12),
            DinoSize::Large => (1024, 16, 24),
            DinoSize::Giant => (1536, 24, 40),
        };
        Encoder {
            dim,
            heads,
            hidden: 4 * dim,
            blocks,
            eps: 1e-6,
            qkv_bias: true,
        }
    }

    /// Whether the feed-forward layers are SwiGLU (`ffn_layer="swiglufused"`: ViT-g).
    pub fn swiglu(&self) -> bool {
        self.size == DinoSize::Giant
    }

    /// The parameter count DINOv2's README gives, in millions.
    pub fn published_params_m(&self) -> usize {
        match self.size {
            DinoSize::Small => 21,
            DinoSize::Base => 86,
            DinoSize::Large => 300,
            DinoSize::Giant => 1100,
        }
    }

    /// Number of register tokens.
    pub fn register_count(&self) -> usize {
        if self.registers {
            REGISTERS
        } else {
            0
        }
    }
}

/// Hidden width of DINOv2's fused SwiGLU for an MLP of `hidden`: `2/3` of it, rounded up to
/// a multiple of 8 (4096 for ViT-g's 6144).
pub fn swiglu_hidden(hidden: usize) -> usize {
    (hidden * 2 / 3).div_ceil(8) * 8
}

/// What the graph returns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DinoOutput {
    /// The patch tokens as a `N×D×H/14×W/14` feature map.
    #[default]
    PatchMap,
    /// The class token, `N×D`.
    ClassToken,
    /// The patch map as `output` and the class token as `cls` (SALAD, MegaLoc).
    Both,
}

impl std::str::FromStr for DinoOutput {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s {
            "patches" => DinoOutput::PatchMap,
            "cls" => DinoOutput::ClassToken,
            "both" => DinoOutput::Both,
            _ => bail!("unknown DINOv2 output {s:?}; known: patches, cls, both"),
        })
    }
}

/// The DINOv2 options of `vgloc models build`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct DinoOptions {
    /// Prefix of the backbone's names in the checkpoint; `None`: found from where
    /// `patch_embed.proj.weight` is.
    pub prefix: Option<String>,
    /// What the graph returns.
    pub output: DinoOutput,
    /// Leave out the final `norm` (BoQ); its tensors must still be in the checkpoint.
    pub skip_final_norm: bool,
    /// How an image reaches the input: the size given must be a multiple of 14
    /// ([`FitChoice::Resize`]), or is rounded to one after a first resize to it
    /// ([`FitChoice::Round`], MegaLoc's forward).
    pub fit: FitChoice,
}

/// The tensors a DINOv2 of geometry `e` (`blocks` of them) with `registers` tokens and a
/// `grid`×`grid` position embedding has in its state dict, without `mask_token`.
pub fn expected_tensors(
    e: &Encoder,
    registers: usize,
    grid: usize,
    swiglu: bool,
) -> Vec<(String, Vec<usize>)> {
    let d = e.dim;
    let mut t = vec![
        ("cls_token".to_string(), vec![1, 1, d]),
        ("pos_embed".into(), vec![1, 1 + grid * grid, d]),
        ("patch_embed.proj.weight".into(), vec![d, 3, PATCH, PATCH]),
        ("patch_embed.proj.bias".into(), vec![d]),
        ("norm.weight".into(), vec![d]),
        ("norm.bias".into(), vec![d]),
    ];
    if registers > 0 {
        t.push(("register_tokens".into(), vec![1, registers, d]));
    }
    let ffn: Vec<(&str, usize, usize)> = match swiglu {
        true => {
            let h = swiglu_hidden(e.hidden);
            vec![("mlp.w12", 2 * h, d), ("mlp.w3", d, h)]
        }
        false => vec![("mlp.fc1", e.hidden, d), ("mlp.fc2", d, e.hidden)],
    };
    for i in 0..e.blocks {
        let mut add = |k: &str, s: Vec<usize>| t.push((format!("blocks.{i}.{k}"), s));
        for n in ["norm1", "norm2"] {
            add(&format!("{n}.weight"), vec![d]);
            add(&format!("{n}.bias"), vec![d]);
        }
        for (k, out, inp) in [("attn.qkv", 3 * d, d), ("attn.proj", d, d)]
            .into_iter()
            .chain(ffn.iter().copied())
        {
            add(&format!("{k}.weight"), vec![out, inp]);
            add(&format!("{k}.bias"), vec![out]);
        }
        add("ls1.gamma", vec![d]);
        add("ls2.gamma", vec![d]);
    }
    t
}

/// Parameters of the checkpoint's backbone (no `mask_token`), as the published counts take
/// them: 22.06 M for ViT-S/14, 86.58 M for ViT-B/14 (37×37 grid).
pub fn dinov2_params(e: &Encoder, registers: usize, grid: usize, swiglu: bool) -> usize {
    expected_tensors(e, registers, grid, swiglu)
        .iter()
        .map(|(_, s)| s.iter().product::<usize>())
        .sum()
}

/// Checks a loaded state dict against [`expected_tensors`] under `prefix`: every tensor
/// there with its shape, nothing else under the prefix but `mask_token` (and, when the
/// model keeps fewer blocks than the checkpoint, the blocks it drops).
pub(super) fn check_strict(
    sd: &crate::model::pth::StateDict,
    prefix: &str,
    expected: &[(String, Vec<usize>)],
    blocks_cut: Option<usize>,
) -> Result<()> {
    let exp: std::collections::BTreeMap<&str, &[usize]> = expected
        .iter()
        .map(|(k, s)| (k.as_str(), s.as_slice()))
        .collect();
    let mut problems = Vec::new();
    let missing: Vec<&str> = exp
        .keys()
        .filter(|k| !sd.contains_key(&format!("{prefix}{k}")))
        .copied()
        .collect();
    if missing.len() == exp.len() {
        let some: Vec<&str> = sd.keys().take(4).map(String::as_str).collect();
        bail!(
            "the checkpoint has no DINOv2 tensors under the prefix {prefix:?} (no {prefix}cls_token, \
             {prefix}blocks.0.attn.qkv.weight, …); its {} keys begin {} (set the prefix)",
            sd.len(),
            some.join(", ")
        );
    }
    let list = |v: &[String]| {
        let more = v.len().saturating_sub(6);
        let head = v.iter().take(6).cloned().collect::<Vec<_>>().join(", ");
        if more > 0 {
            format!("{head} and {more} more")
        } else {
            head
        }
    };
    if !missing.is_empty() {
        let v: Vec<String> = missing
            .iter()
            .map(|k| format!("{prefix}{k} {:?}", exp[k]))
            .collect();
        problems.push(format!("missing {}", list(&v)));
    }
    let mut shapes = Vec::new();
    let mut extra = Vec::new();
    for (k, t) in sd
        .range(prefix.to_string()..)
        .take_while(|(k, _)| k.starts_with(prefix))
    {
        let key = &k[prefix.len()..];
        match exp.get(key) {
            Some(s) if t.shape != *s => {
                shapes.push(format!("{k} is {:?}, expected {s:?}", t.shape))
            }
            Some(_) => {}
            None if key == "mask_token" => {}
            None if blocks_cut.is_some_and(|n| block_index(key).is_some_and(|i| i >= n)) => {}
            None => extra.push(format!("{k} {:?}", t.shape)),
        }
    }
    if !shapes.is_empty() {
        problems.push(format!("mis-shaped {}", list(&shapes)));
    }
    if !extra.is_empty() {
        problems.push(format!("unexpected {}", list(&extra)));
    }
    ensure!(
        problems.is_empty(),
        "the checkpoint does not fit this DINOv2: {}",
        problems.join("; ")
    );
    Ok(())
}

fn block_index(key: &str) -> Option<usize> {
    key.strip_prefix("blocks.")?.split_once('.')?.0.parse().ok()
}

#[cfg(test)]
#[path = "dinov2_tests.rs"]
mod tests;
