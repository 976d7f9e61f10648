//! `vgloc models import METHOD`: a released checkpoint of a method, read with its own
//! names, as vgloc's backbone (ONNX + sidecar) and head file.
//!
//! BoQ (`VPRModel` of `amaralibey/Bag-of-Queries`, a plain state dict) saves `backbone.*` and
//! `aggregator.*` ([`super::import_heads::boq_head`]): its DINOv2 model (`dinov2_12288.pth`)
//! has ViT-B/14 under `backbone.dino.`, run without the final norm, the class token dropped,
//! evaluated at 322×322; its ResNet-50 model (`resnet50_16384.pth`) `backbone.net.N.*`, the
//! children conv1, bn1, relu, maxpool, layer1..3 (cut after layer3), at 384×384.
//!
//! SALAD (`dino_salad.ckpt`: `backbone.model.*` + `aggregator.*`) runs DINOv2 with its final
//! norm and hands the class token to the head (`return_token`, `norm_layer`), at 322×322.
//! MegaLoc (`model.safetensors`: `backbone.*` + `aggregator.agg.*`, `aggregator.linear.*`)
//! the same, its forward rounding each side to a multiple of 14 (322×322 by default).
//! The DINOv2 geometry is read from the tensors ([`super::import_dinov2`]).
//!
//! MixVPR (`VPRModel`, a Lightning `.ckpt`: the weights under `state_dict`) saves
//! `backbone.model.*`, torchvision's ResNet-50 without `layer4` (cut after `layer3`, 1024
//! channels, stride 16), and `aggregator.*` ([`super::import_mixvpr`]); it evaluates at
//! 320×320 (20×20 maps, which its row projection is made for).
//!
//! CosPlace and EigenPlaces (`GeoLocalizationNet`) save `backbone.N.*`, torchvision's
//! ResNet-50 children without the pooling and the classifier (conv1 = 0, bn1 = 1, layer1..4
//! = 4..7), and `aggregation.{1.p, 3.weight, 3.bias}`, GeM-FC (L2 over channels, GeM, Linear,
//! L2: vgloc's `gem --l2 before_pool` with its `fc`). Both evaluate at the images' own size;
//! vgloc's default is [`DEFAULT_SIZE`].
//!
//! Everything is read and checked before anything is written: a file of another method, a
//! truncated file, or a missing or mis-shaped tensor is an error naming the tensor (and the
//! shapes), and then no file exists.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

use super::file::{HeadFile, HEAD_FORMAT};
use super::import::head_from_state_dict;
use super::import_dinov2::{self, DinoUse};
use super::import_heads::{boq_head, salad_head};
use super::import_mixvpr::mixvpr_head;
use crate::aggregate::Aggregator;
use crate::model::pth::{load_checkpoint, StateDict};
use crate::model::zoo::{self, Arch, BuildOptions, BuiltModel};
use crate::model::FitChoice;

named_enum! {
    /// The methods `vgloc models import` reads from their own checkpoints.
    Method("method") {
        /// CosPlace (Berton et al. 2022): ResNet-50 + GeM-FC.
        Cosplace = "cosplace",
        /// EigenPlaces (Berton et al. 2023): CosPlace's network, another training.
        Eigenplaces = "eigenplaces",
        /// MixVPR (Ali-bey et al. 2023): ResNet-50 cut after layer3 + feature mixers.
        Mixvpr = "mixvpr",
        /// BoQ (Ali-bey et al. 2024) on DINOv2 ViT-B/14 (`dinov2_12288.pth`).
        BoqDinov2 = "boq-dinov2",
        /// BoQ on ResNet-50 cut after layer3 (`resnet50_16384.pth`).
        BoqResnet50 = "boq-resnet50",
        /// SALAD (Izquierdo & Civera 2024): DINOv2 ViT-B/14 + SALAD (`dino_salad.ckpt`).
        Salad = "salad",
        /// MegaLoc (Berton & Masone 2025): DINOv2 ViT-B/14 + SALAD + Linear
        /// (`model.safetensors`).
        Megaloc = "megaloc",
    }
}

/// Input size of CosPlace and EigenPlaces in vgloc (height, width): the benchmark's 480×640
/// (both methods run at the images' native size, Pitts30k's and MSLS's are 480×640).
pub const DEFAULT_SIZE: (usize, usize) = (480, 640);

/// MixVPR's evaluation size.
pub const MIXVPR_SIZE: (usize, usize) = (320, 320);

/// The evaluation size of SALAD, MegaLoc and BoQ on DINOv2.
pub const DINOV2_SIZE: (usize, usize) = (322, 322);

/// BoQ's evaluation size on ResNet-50.
pub const BOQ_RESNET_SIZE: (usize, usize) = (384, 384);

impl Method {
    /// The input size `vgloc models import` builds at without `--resize`.
    pub fn default_size(self) -> (usize, usize) {
        match self {
            Method::Mixvpr => MIXVPR_SIZE,
            Method::Cosplace | Method::Eigenplaces => DEFAULT_SIZE,
            Method::BoqResnet50 => BOQ_RESNET_SIZE,
            Method::BoqDinov2 | Method::Salad | Method::Megaloc => DINOV2_SIZE,
        }
    }

    /// Whether the backbone is the full ResNet-50 (after layer4) rather than cut after layer3.
    fn conv5(self) -> bool {
        matches!(self, Method::Cosplace | Method::Eigenplaces)
    }

    /// Whether its backbone is DINOv2 (else ResNet-50).
    pub fn is_dinov2(self) -> bool {
        self.dinov2().is_some()
    }

    /// How the method runs DINOv2, `None` for the ResNet-50 methods.
    fn dinov2(self) -> Option<DinoUse> {
        let (prefix, final_norm, class_token, fit) = match self {
            Method::BoqDinov2 => ("backbone.dino.", false, false, FitChoice::Resize),
            Method::Salad => ("backbone.model.", true, true, FitChoice::Resize),
            Method::Megaloc => ("backbone.", true, true, FitChoice::Round),
            _ => return None,
        };
        Some(DinoUse {
            prefix,
            final_norm,
            class_token,
            fit,
        })
    }

    /// The stem of the files written: `cosplace-resnet50`, `boq-dinov2`, `megaloc-dinov2`, …
    pub fn stem(self) -> String {
        match self {
            Method::BoqDinov2 | Method::BoqResnet50 => self.to_string(),
            m if m.is_dinov2() => format!("{m}-dinov2"),
            m => format!("{m}-resnet50"),
        }
    }
}

/// What `vgloc models import` may change of a method's defaults.
#[derive(Debug, Clone, Copy, Default)]
pub struct MethodOptions {
    /// Input size (height, width); `None`: [`Method::default_size`].
    pub size: Option<(usize, usize)>,
    /// DINOv2's attention heads, which the tensors do not give (small test models); `None`:
    /// the published count, or one per 64 channels.
    pub heads: Option<usize>,
}

/// A method's model, read and checked, not written yet.
pub struct Imported {
    /// The backbone and its sidecar.
    pub backbone: BuiltModel,
    /// The head.
    pub head: Aggregator,
    /// The checkpoint it came from.
    pub weights: PathBuf,
}

/// The tensors a method's checkpoint must hold (beyond the backbone's own, which the build
/// checks one by one).
fn required(method: Method) -> &'static [&'static str] {
    match method {
        Method::Cosplace | Method::Eigenplaces => &[
            "backbone.0.weight",
            "aggregation.1.p",
            "aggregation.3.weight",
            "aggregation.3.bias",
        ],
        Method::Mixvpr => &[
            "backbone.model.conv1.weight",
            "aggregator.channel_proj.weight",
            "aggregator.row_proj.weight",
            "aggregator.mix.0.mix.0.weight",
        ],
        Method::BoqDinov2 => &[
            "backbone.dino.patch_embed.proj.weight",
            "aggregator.proj_c.weight",
            "aggregator.boqs.0.queries",
        ],
        Method::BoqResnet50 => &[
            "backbone.net.0.weight",
            "aggregator.proj_c.weight",
            "aggregator.boqs.0.queries",
        ],
        Method::Salad => &[
            "backbone.model.patch_embed.proj.weight",
            "aggregator.score.0.weight",
            "aggregator.dust_bin",
        ],
        Method::Megaloc => &[
            "backbone.patch_embed.proj.weight",
            "aggregator.agg.score.0.weight",
            "aggregator.linear.weight",
        ],
    }
}

/// Refuses a state dict that lacks one of `method`'s names, naming what is missing.
fn check_names(method: Method, sd: &StateDict) -> Result<()> {
    let missing: Vec<&str> = required(method)
        .iter()
        .copied()
        .filter(|k| !sd.contains_key(*k))
        .collect();
    if !missing.is_empty() {
        let some: Vec<&str> = sd.keys().take(4).map(String::as_str).collect();
        bail!(
            "not a checkpoint of {method}: it has no {} (its {} tensors start {})",
            missing.join(", "),
            sd.len(),
            some.join(", ")
        );
    }
    Ok(())
}

/// Reads `weights` as `method`'s checkpoint and builds its model at `size` (default
/// [`Method::default_size`]); writes nothing.
pub fn import_method(
    method: Method,
    weights: &Path,
    size: Option<(usize, usize)>,
) -> Result<Imported> {
    import_method_with(method, weights, MethodOptions { size, heads: None })
}

/// [`import_method`] with all of [`MethodOptions`].
pub fn import_method_with(method: Method, weights: &Path, o: MethodOptions) -> Result<Imported> {
    if o.heads.is_some() && !method.is_dinov2() {
        bail!("--heads applies to the DINOv2 methods, not to {method} (ResNet-50)");
    }
    let sd = load_checkpoint(weights)?;
    let what = || format!("importing {} as {method}", weights.display());
    check_names(method, &sd).with_context(what)?;
    let size = o.size.unwrap_or(method.default_size());
    let (mut backbone, head) = match method.dinov2() {
        Some(how) => dinov2_method(method, &sd, weights, how, size, o.heads),
        None => resnet_method(method, &sd, weights, size),
    }
    .with_context(what)?;
    backbone.card.name = method.stem();
    Ok(Imported {
        backbone,
        head,
        weights: weights.to_path_buf(),
    })
}

/// The DINOv2 methods: the backbone as the method runs it, then its head.
fn dinov2_method(
    method: Method,
    sd: &StateDict,
    weights: &Path,
    how: DinoUse,
    size: (usize, usize),
    heads: Option<usize>,
) -> Result<(BuiltModel, Aggregator)> {
    let backbone = import_dinov2::backbone(sd, weights, how, size, heads)?;
    let channels = backbone.card.channels.unwrap_or(0);
    let head = match method {
        Method::BoqDinov2 => boq_head(sd, channels)?,
        Method::Salad => salad_head(sd, "aggregator.", channels, None)?,
        _ => salad_head(sd, "aggregator.agg.", channels, Some("aggregator.linear."))?,
    };
    Ok((backbone, head))
}

/// The ResNet-50 methods: the backbone from torchvision's names, then the head.
fn resnet_method(
    method: Method,
    sd: &StateDict,
    weights: &Path,
    size: (usize, usize),
) -> Result<(BuiltModel, Aggregator)> {
    let opts = BuildOptions {
        weights: Some(weights.to_path_buf()),
        size: Some(size),
        ..Default::default()
    };
    let conv5 = method.conv5();
    let backbone = zoo::build(Arch::ResNet { depth: 50, conv5 }, &opts)?;
    let channels = backbone.card.channels.unwrap_or(0);
    match method {
        Method::Mixvpr => {
            // ResNet's stride-16 map: each stride-2 step rounds up (k = 3 or 7, padding k / 2).
            let map = |s: usize| (0..4).fold(s, |s, _| s.div_ceil(2));
            let head = mixvpr_head(sd, channels, (map(size.0), map(size.1)))?;
            return Ok((backbone, head));
        }
        Method::BoqResnet50 => return Ok((backbone, boq_head(sd, channels)?)),
        _ => {}
    }
    let head = head_from_state_dict(sd)?;
    let Some(Aggregator::Gem(gem)) = &head else {
        bail!("the aggregation is not GeM-FC");
    };
    if let Some(fc) = &gem.fc {
        if fc.in_dim != channels {
            bail!(
                "aggregation.3.weight has shape [{}, {}], but the backbone gives {channels} \
                 channels (expected [{}, {channels}])",
                fc.out_dim,
                fc.in_dim,
                fc.out_dim
            );
        }
    }
    Ok((backbone, head.expect("matched above")))
}

impl Imported {
    /// Writes `dir/NAME.onnx`, its sidecar and `dir/NAME.head.json`; returns the paths of
    /// the model and the head.
    pub fn save(&self, dir: &Path) -> Result<(PathBuf, PathBuf)> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let model = self.backbone.save(dir)?;
        let head = HeadFile {
            backbone: None,
            format: HEAD_FORMAT.into(),
            aggregator: self.head.clone(),
            channels: self.backbone.card.channels.unwrap_or(0),
            model_sha256: Some(zoo::sha256_file(&model)?),
            source: format!("checkpoint {}", self.weights.display()),
            sequence: None,
        };
        let path = model.with_extension("head.json");
        head.save(&path)?;
        Ok((model, path))
    }
}

#[cfg(test)]
#[path = "import_method_tests.rs"]
mod tests;
