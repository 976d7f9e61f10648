//! Built-in backbones, written as ONNX + sidecar by `vgloc models build|import`.
//!
//! * [`tiny`]: a small random CNN for tests and demos;
//! * [`resnet`], [`vgg`]: the torchvision architectures used by the deep visual
//!   geo-localization benchmark (ResNet-18/50/101 cut after `layer3` = conv4 or `layer4` =
//!   conv5, VGG-16 convolutional features), random He weights or a torchvision state dict;
//! * [`efficientnet`]: EfficientNet-Lite0/1/2 with the pretrained weights published on PyPI;
//! * transformer backbones ([`tblocks`]): [`vit`] ViT-B/16 and [`cct`] CCT-14/7x2 (one frame
//!   at a time: per-frame tokens), [`timesformer`] TimeSformer-B (a whole-clip model: one
//!   descriptor per clip of F frames), random
//!   weights or a PyTorch checkpoint with the original repositories' names;
//! * [`dinov2`]: DINOv2 ViT-S/B/L/g/14 with or without registers (SALAD's, MegaLoc's and
//!   BoQ's backbone), from any checkpoint layout ([`crate::model::pth::load_checkpoint`]).

pub mod cct;
pub mod dinov2;
mod dinov2_graph;
pub mod dinov2_pos;
pub mod efficientnet;
mod params;
pub mod resnet;
pub mod tblocks;
pub mod timesformer;
pub mod tiny;
pub mod vgg;
pub mod vit;

pub use params::Params;

pub use efficientnet::{import_efficientnet, ImportOptions, LiteVariant};

use crate::model::onnx_build::save_model;
use crate::model::pth::StateDict;
use crate::model::ModelCard;
use crate::rng::Rng;
use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use tract_onnx::pb::ModelProto;

/// A model ready to be written: the graph and its sidecar.
#[derive(Debug, Clone)]
pub struct BuiltModel {
    /// The ONNX graph.
    pub model: ModelProto,
    /// The sidecar (`card.name` is the file stem).
    pub card: ModelCard,
}

impl BuiltModel {
    /// Writes `dir/NAME.onnx` and `dir/NAME.json`; returns the `.onnx` path.
    pub fn save(&self, dir: &Path) -> Result<PathBuf> {
        let path = dir.join(format!("{}.onnx", self.card.name));
        save_model(&self.model, &path)?;
        self.card.save(&path)?;
        Ok(path)
    }
}

/// The architectures `vgloc models build` knows.
pub const ARCHITECTURES: [&str; 19] = [
    "tiny",
    "vgg16",
    "resnet18-conv4",
    "resnet18-conv5",
    "resnet50-conv4",
    "resnet50-conv5",
    "resnet101-conv4",
    "resnet101-conv5",
    "vit-b16",
    "timesformer-b16",
    "cct-14-7x2",
    "dinov2-vits14",
    "dinov2-vitb14",
    "dinov2-vitl14",
    "dinov2-vitg14",
    "dinov2-vits14-reg",
    "dinov2-vitb14-reg",
    "dinov2-vitl14-reg",
    "dinov2-vitg14-reg",
];

/// An architecture for `vgloc models build`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arch {
    /// [`tiny`].
    Tiny,
    /// VGG-16 convolutional features without the last max pool.
    Vgg16,
    /// ResNet-`depth` (18, 50 or 101) cut after `layer3` (`conv5 == false`) or `layer4`.
    ResNet {
        /// 18, 50 or 101.
        depth: usize,
        /// Keep `layer4` (conv5_x).
        conv5: bool,
    },
    /// [`vit`]: ViT-B/16, per-frame tokens.
    Vit,
    /// [`timesformer`]: TimeSformer-B, divided space-time attention, one descriptor per clip.
    Timesformer,
    /// [`cct`]: CCT-14/7x2, per-frame tokens (or SeqPool).
    Cct,
    /// [`dinov2`]: a DINOv2 ViT/14, patch map and/or class token.
    Dinov2(dinov2::DinoArch),
}

impl std::str::FromStr for Arch {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        let lower = s.to_ascii_lowercase();
        let arch = match lower.as_str() {
            "tiny" => Arch::Tiny,
            "vgg16" => Arch::Vgg16,
            "vit-b16" => Arch::Vit,
            "timesformer-b16" => Arch::Timesformer,
            "cct-14-7x2" => Arch::Cct,
            other if dinov2::DinoArch::parse(other).is_some() => {
                Arch::Dinov2(dinov2::DinoArch::parse(other).expect("just parsed"))
            }
            other => match other
                .strip_prefix("resnet")
                .and_then(|r| r.split_once("-conv"))
            {
                Some((d @ ("18" | "50" | "101"), c @ ("4" | "5"))) => Arch::ResNet {
                    depth: d.parse()?,
                    conv5: c == "5",
                },
                _ => bail!(
                    "unknown architecture {s:?}; known: {}",
                    ARCHITECTURES.join(", ")
                ),
            },
        };
        Ok(arch)
    }
}

impl Arch {
    /// The canonical name (also the default file stem).
    pub fn name(&self) -> String {
        match self {
            Arch::Tiny => "tiny".into(),
            Arch::Vgg16 => "vgg16".into(),
            Arch::ResNet { depth, conv5 } => {
                format!("resnet{depth}-conv{}", if *conv5 { 5 } else { 4 })
            }
            Arch::Vit => "vit-b16".into(),
            Arch::Timesformer => "timesformer-b16".into(),
            Arch::Cct => "cct-14-7x2".into(),
            Arch::Dinov2(d) => d.name(),
        }
    }

    /// Whether it is a transformer backbone (ViT, TimeSformer, CCT, DINOv2), built by
    /// [`build`] at 224×224 by default.
    pub fn is_transformer(&self) -> bool {
        matches!(
            self,
            Arch::Vit | Arch::Timesformer | Arch::Cct | Arch::Dinov2(_)
        )
    }
}

/// Options of `vgloc models build`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct BuildOptions {
    /// A torchvision state dict (`.pth`); random He weights when `None`.
    pub weights: Option<PathBuf>,
    /// Input size (height, width); `None`: the architecture's default (120×160 for `tiny`,
    /// 480×640 — the benchmark's resolution — for ResNet and VGG, 224×224 for the
    /// transformers).
    pub size: Option<(usize, usize)>,
    /// Seed of the random weights.
    pub seed: u64,
    /// Blocks, frames, width… of the transformer backbones.
    pub transformer: tblocks::TransformerOptions,
    /// Prefix, output and final norm of the DINOv2 backbones.
    pub dinov2: dinov2::DinoOptions,
}

/// Builds `arch` in memory.
pub fn build(arch: Arch, opts: &BuildOptions) -> Result<BuiltModel> {
    if !arch.is_transformer() && opts.transformer != tblocks::TransformerOptions::default() {
        bail!(
            "--blocks, --frames, --width, --heads and --seqpool apply to the transformer backbones (vit-b16, timesformer-b16, cct-14-7x2), not to {}",
            arch.name()
        );
    }
    let is_dino = matches!(arch, Arch::Dinov2(_));
    if !is_dino && opts.dinov2 != dinov2::DinoOptions::default() {
        bail!(
            "--prefix, --dinov2-output, --no-final-norm and --fit apply to the DINOv2 backbones, not to {}",
            arch.name()
        );
    }
    let loaded = match &opts.weights {
        Some(p) => {
            let sd = match is_dino {
                true => crate::model::pth::load_checkpoint(p)?,
                false => crate::model::pth::load_pth(p)?,
            };
            let sd = match arch.is_transformer() {
                true => sd,
                false => dvgb_to_torchvision(sd, arch),
            };
            Some((sd, p.clone(), sha256_file(p)?))
        }
        None => None,
    };
    let mut params = match &loaded {
        Some((sd, ..)) => Params::from_state_dict(sd),
        None => Params::Random(Rng::new(opts.seed)),
    };
    let mut built = match arch {
        Arch::Tiny => {
            if opts.weights.is_some() {
                bail!("tiny has no pretrained weights; leave out --weights");
            }
            let (h, w) = opts.size.unwrap_or(tiny::TINY_SIZE);
            tiny::tiny_model(opts.seed, h, w)
        }
        Arch::Vgg16 => vgg::build_vgg16(&mut params, opts.size.unwrap_or((480, 640)))?,
        Arch::ResNet { depth, conv5 } => {
            resnet::build_resnet(&mut params, depth, conv5, opts.size.unwrap_or((480, 640)))?
        }
        Arch::Dinov2(d) => {
            let size = opts.size.unwrap_or((224, 224));
            dinov2::build_dinov2(d, &mut params, size, &opts.transformer, &opts.dinov2)?
        }
        Arch::Vit | Arch::Timesformer | Arch::Cct => {
            let (size, t) = (opts.size.unwrap_or((224, 224)), &opts.transformer);
            match arch {
                Arch::Vit => vit::build_vit(&mut params, size, t)?,
                Arch::Timesformer => timesformer::build_timesformer(&mut params, size, t)?,
                _ => cct::build_cct(&mut params, size, t)?,
            }
        }
    };
    if let Some((_, path, sha)) = loaded {
        let source = if is_dino {
            "checkpoint"
        } else if arch.is_transformer() {
            "PyTorch checkpoint"
        } else {
            "torchvision state dict"
        };
        built.card.provenance = Some(format!("{source} {}", path.display()));
        built.card.weights_sha256 = Some(sha);
    } else if arch != Arch::Tiny {
        built.card.provenance = Some(format!("random weights, seed {}", opts.seed));
    }
    built.card.preprocess.validate()?;
    Ok(built)
}

/// Builds `arch` and writes it into `out_dir`; returns the `.onnx` path.
pub fn build_to(arch: Arch, opts: &BuildOptions, out_dir: &Path) -> Result<PathBuf> {
    build(arch, opts)?.save(out_dir)
}

/// Renames a checkpoint whose backbone is an `nn.Sequential` of torchvision's children to
/// torchvision's keys: the deep visual geo-localization benchmark's, CosPlace's and
/// EigenPlaces' `[module.]backbone.N.*` (possibly nested under `model_state_dict.`), and
/// BoQ-ResNet's `backbone.net.N.*` (conv1, bn1, relu, maxpool, layer1…). Other state dicts
/// (torchvision's own names, MixVPR's `backbone.model.*`, found by [`Params`]) are returned
/// unchanged.
pub fn dvgb_to_torchvision(sd: StateDict, arch: Arch) -> StateDict {
    let full = sd.keys().find_map(|k| {
        let p = k.strip_suffix("0.weight")?;
        (p.ends_with("backbone.") || p.ends_with("backbone.net.")).then(|| p.to_string())
    });
    let Some(full) = full else {
        return sd;
    };
    let resnet = [
        "conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4",
    ];
    let rename = |k: &str| -> Option<String> {
        let (idx, tail) = k.strip_prefix(&full)?.split_once('.')?;
        let name = match arch {
            Arch::Vgg16 => format!("features.{idx}"),
            _ => resnet.get(idx.parse::<usize>().ok()?)?.to_string(),
        };
        Some(format!("{name}.{tail}"))
    };
    sd.iter()
        .filter_map(|(k, v)| Some((rename(k)?, v.clone())))
        .collect()
}

/// Hex SHA-256 of a file.
pub fn sha256_file(path: &Path) -> Result<String> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// The download cache: `$VGLOC_CACHE`, else `~/.cache/vgloc`.
pub fn cache_dir() -> Result<PathBuf> {
    if let Some(d) = std::env::var_os("VGLOC_CACHE").filter(|d| !d.is_empty()) {
        return Ok(PathBuf::from(d));
    }
    match std::env::var_os("HOME").filter(|d| !d.is_empty()) {
        Some(h) => Ok(PathBuf::from(h).join(".cache").join("vgloc")),
        None => bail!("neither VGLOC_CACHE nor HOME is set: set VGLOC_CACHE to a cache folder"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::pth::Tensor;

    #[test]
    fn architecture_names_round_trip_and_unknown_ones_are_listed() {
        for name in ARCHITECTURES {
            assert_eq!(name.parse::<Arch>().unwrap().name(), name);
        }
        let err = "resnet34-conv4".parse::<Arch>().unwrap_err().to_string();
        assert!(
            err.contains("unknown architecture") && err.contains("resnet101-conv5"),
            "{err}"
        );
    }

    #[test]
    fn state_dict_errors_name_key_and_shapes() {
        let mut sd = StateDict::new();
        sd.insert(
            "module.conv1.weight".into(),
            Tensor::new(vec![2, 3, 1, 1], vec![0.0; 6]),
        );
        let mut p = Params::from_state_dict(&sd);
        assert!(p.conv("conv1", 2, 3, 1, 1, false).is_ok());
        let e = p.conv("conv1", 4, 3, 1, 1, false).unwrap_err().to_string();
        assert!(
            e.contains("module.conv1.weight")
                && e.contains("[2, 3, 1, 1]")
                && e.contains("[4, 3, 1, 1]"),
            "{e}"
        );
        let e = p.bn("bn1", 2, 1e-5).unwrap_err().to_string();
        assert!(e.contains("module.bn1.weight"), "{e}");
    }
}
