//! `vgloc models import cosplace|eigenplaces`: a released checkpoint of a method, read with
//! its own names, as vgloc's backbone (ONNX + sidecar) and head file.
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
    }
}

/// Input size of CosPlace and EigenPlaces in vgloc (height, width): the benchmark's 480×640
/// (both methods run at the images' native size, Pitts30k's and MSLS's are 480×640).
pub const DEFAULT_SIZE: (usize, usize) = (480, 640);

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
            "not a {method} checkpoint: it has no {} (its {} tensors start {})",
            missing.join(", "),
            sd.len(),
            some.join(", ")
        );
    }
    Ok(())
}

/// Reads `weights` as `method`'s checkpoint and builds its model at `size` (default
/// [`DEFAULT_SIZE`]); writes nothing.
pub fn import_method(
    method: Method,
    weights: &Path,
    size: Option<(usize, usize)>,
) -> Result<Imported> {
    let sd = load_checkpoint(weights)?;
    let what = || format!("importing {} as {method}", weights.display());
    check_names(method, &sd).with_context(what)?;
    let opts = BuildOptions {
        weights: Some(weights.to_path_buf()),
        size: Some(size.unwrap_or(DEFAULT_SIZE)),
        ..Default::default()
    };
    let mut backbone = zoo::build(
        Arch::ResNet {
            depth: 50,
            conv5: true,
        },
        &opts,
    )
    .with_context(what)?;
    backbone.card.name = format!("{method}-resnet50");
    let head = head_from_state_dict(&sd).with_context(what)?;
    let Some(Aggregator::Gem(gem)) = &head else {
        bail!("{}: the aggregation is not GeM-FC", what());
    };
    let channels = backbone.card.channels.unwrap_or(0);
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
mod tests {
    use super::*;
    use crate::model::pth::checkpoint_tests::state_dict_zip;

    /// The narrow ResNet-50 of `bench/parity/resnet50.py` (64 channels after layer4) under
    /// CosPlace's names, with a GeM-FC of `fc` = (out, in) beside it; `drop`: a name left out.
    fn cosplace_file(fc: (usize, usize), drop: &str) -> Vec<u8> {
        let fixture = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/tests/fixtures/zoo/resnet50_w32.pth"
        );
        let sd = load_checkpoint(Path::new(fixture)).unwrap();
        let children = [
            "conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4",
        ];
        let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = sd
            .iter()
            .filter(|(k, t)| t.is_float() && !k.ends_with("num_batches_tracked"))
            .map(|(k, t)| {
                let (head, tail) = k.split_once('.').unwrap();
                let i = children.iter().position(|c| *c == head).unwrap();
                (
                    format!("backbone.{i}.{tail}"),
                    t.shape.clone(),
                    t.data.clone(),
                )
            })
            .collect();
        tensors.push(("aggregation.1.p".into(), vec![1], vec![3.0]));
        tensors.push((
            "aggregation.3.weight".into(),
            vec![fc.0, fc.1],
            vec![0.01; fc.0 * fc.1],
        ));
        tensors.push(("aggregation.3.bias".into(), vec![fc.0], vec![0.0; fc.0]));
        tensors.retain(|(k, ..)| k != drop);
        state_dict_zip(&tensors, "")
    }

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("vgloc-import-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_cosplace_checkpoint_becomes_a_backbone_and_a_gem_fc_head() {
        let d = dir("ok");
        let weights = d.join("cosplace.pth");
        std::fs::write(&weights, cosplace_file((8, 64), "")).unwrap();
        let imported = import_method(Method::Cosplace, &weights, Some((64, 96))).unwrap();
        let out = d.join("out");
        let (model, head) = imported.save(&out).unwrap();
        assert_eq!(model, out.join("cosplace-resnet50.onnx"));
        let head = HeadFile::load(&head).unwrap();
        let Aggregator::Gem(g) = &head.aggregator else {
            panic!("not GeM")
        };
        assert_eq!(
            (g.p, g.fc.as_ref().map(|f| (f.out_dim, f.in_dim))),
            (3.0, Some((8, 64)))
        );
        assert_eq!(head.channels, 64);
        let card = crate::model::ModelCard::load_for(&model).unwrap().unwrap();
        assert_eq!((card.preprocess.height, card.preprocess.width), (64, 96));
        let _ = std::fs::remove_dir_all(&d);
    }

    #[test]
    fn bad_checkpoints_are_refused_by_name_and_nothing_is_written() {
        let d = dir("bad");
        let out = d.join("out");
        let full = cosplace_file((8, 64), "");
        let cases: [(&str, Vec<u8>, &str); 4] = [
            // Another method's file: MixVPR's names.
            (
                "mixvpr.ckpt",
                state_dict_zip(
                    &[("backbone.model.conv1.weight".into(), vec![1], vec![0.0])],
                    "state_dict",
                ),
                "not a cosplace checkpoint: it has no backbone.0.weight, aggregation.1.p",
            ),
            (
                "truncated.pth",
                full[..full.len() / 2].to_vec(),
                "truncated",
            ),
            (
                "fc.pth",
                cosplace_file((8, 63), ""),
                "aggregation.3.weight has shape [8, 63], but the backbone gives 64 channels",
            ),
            (
                "missing.pth",
                cosplace_file((8, 64), "backbone.6.0.conv2.weight"),
                "layer3.0.conv2.weight",
            ),
        ];
        for (name, bytes, want) in cases {
            let weights = d.join(name);
            std::fs::write(&weights, bytes).unwrap();
            let e = match import_method(Method::Cosplace, &weights, Some((64, 96))) {
                Ok(i) => i.save(&out).map(|_| ()).unwrap_err(),
                Err(e) => e,
            };
            let e = format!("{e:#}");
            assert!(e.contains(want) && e.contains(name), "{name}: {e}");
            assert!(!out.exists(), "{name}: something was written");
        }
        let _ = std::fs::remove_dir_all(&d);
    }
}
