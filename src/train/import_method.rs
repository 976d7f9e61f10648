//! `vgloc models import cosplace|eigenplaces|mixvpr`: a released checkpoint of a method,
//! read with its own names, as vgloc's backbone (ONNX + sidecar) and head file.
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
use super::import_mixvpr::mixvpr_head;
use crate::aggregate::Aggregator;
use crate::model::pth::{load_checkpoint, StateDict};
use crate::model::zoo::{self, Arch, BuildOptions, BuiltModel};

named_enum! {
    /// The methods `vgloc models import` reads from their own checkpoints.
    Method("method") {
        /// CosPlace (Berton et al. 2022): ResNet-50 + GeM-FC.
        Cosplace = "cosplace",
        /// EigenPlaces (Berton et al. 2023): CosPlace's network, another training.
        Eigenplaces = "eigenplaces",
        /// MixVPR (Ali-bey et al. 2023): ResNet-50 cut after layer3 + feature mixers.
        Mixvpr = "mixvpr",
    }
}

/// Input size of CosPlace and EigenPlaces in vgloc (height, width): the benchmark's 480×640
/// (both methods run at the images' native size, Pitts30k's and MSLS's are 480×640).
pub const DEFAULT_SIZE: (usize, usize) = (480, 640);

/// MixVPR's evaluation size.
pub const MIXVPR_SIZE: (usize, usize) = (320, 320);

impl Method {
    /// The input size `vgloc models import` builds at without `--resize`.
    pub fn default_size(self) -> (usize, usize) {
        match self {
            Method::Mixvpr => MIXVPR_SIZE,
            Method::Cosplace | Method::Eigenplaces => DEFAULT_SIZE,
        }
    }

    /// Whether the backbone is the full ResNet-50 (after layer4) rather than cut after layer3.
    fn conv5(self) -> bool {
        self != Method::Mixvpr
    }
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
    let sd = load_checkpoint(weights)?;
    let what = || format!("importing {} as {method}", weights.display());
    check_names(method, &sd).with_context(what)?;
    let size = size.unwrap_or(method.default_size());
    let opts = BuildOptions {
        weights: Some(weights.to_path_buf()),
        size: Some(size),
        ..Default::default()
    };
    let conv5 = method.conv5();
    let arch = Arch::ResNet { depth: 50, conv5 };
    let mut backbone = zoo::build(arch, &opts).with_context(what)?;
    backbone.card.name = format!("{method}-resnet50");
    let channels = backbone.card.channels.unwrap_or(0);
    if method == Method::Mixvpr {
        // ResNet's stride-16 map: each stride-2 step rounds up (k = 3 or 7, padding k / 2).
        let map = |s: usize| (0..4).fold(s, |s, _| s.div_ceil(2));
        let head = mixvpr_head(&sd, channels, (map(size.0), map(size.1))).with_context(what)?;
        let weights = weights.to_path_buf();
        return Ok(Imported {
            backbone,
            head,
            weights,
        });
    }
    let head = head_from_state_dict(&sd).with_context(what)?;
    let Some(Aggregator::Gem(gem)) = &head else {
        bail!("{}: the aggregation is not GeM-FC", what());
    };
    if let Some(fc) = &gem.fc {
        if fc.in_dim != channels {
            bail!(
                "{}: aggregation.3.weight has shape [{}, {}], but the backbone gives {channels} \
                 channels (expected [{}, {channels}])",
                what(),
                fc.out_dim,
                fc.in_dim,
                fc.out_dim
            );
        }
    }
    Ok(Imported {
        backbone,
        head: head.expect("matched above"),
        weights: weights.to_path_buf(),
    })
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
