//! Where layer parameters come from: random He initialisation or a loaded state dict
//! ([`Params`]).

use crate::model::onnx_build::{BatchNorm, Conv2d};
use crate::model::pth::{StateDict, Tensor};
use crate::rng::Rng;
use anyhow::{bail, Result};

/// Where layer parameters come from: random He initialisation or a loaded state dict.
pub enum Params<'a> {
    /// He-normal convolutions, identity batch norms, zero biases.
    Random(Rng),
    /// A state dict, with the key prefix (`module.`, `backbone.`…) to strip.
    Loaded {
        /// The state dict.
        sd: &'a StateDict,
        /// Prefix prepended to every key looked up.
        prefix: String,
    },
}

impl<'a> Params<'a> {
    /// Wraps a state dict; a common prefix of its keys (DataParallel's `module.`, a nested
    /// `state_dict.` / `model_state_dict.`, TimeSformer's `model.`) is detected from where
    /// `conv1.weight`, `features.0.weight`, `_conv_stem.weight`, `patch_embed.proj.weight`
    /// or `tokenizer.conv_layers.0.0.weight` are found.
    pub fn from_state_dict(sd: &'a StateDict) -> Self {
        let anchors = [
            "conv1.weight",
            "features.0.weight",
            "_conv_stem.weight",
            "patch_embed.proj.weight",
            "tokenizer.conv_layers.0.0.weight",
        ];
        let prefix = sd
            .keys()
            .filter_map(|k| anchors.iter().find_map(|a| k.strip_suffix(a)))
            .min_by_key(|p| p.len())
            .unwrap_or("")
            .to_string();
        Params::Loaded { sd, prefix }
    }

    /// The tensor `key` (after the prefix), checked to have `shape`.
    pub fn tensor(&self, key: &str, shape: &[usize]) -> Result<Option<&'a Tensor>> {
        let Params::Loaded { sd, prefix } = self else {
            return Ok(None);
        };
        let full = format!("{prefix}{key}");
        let Some(t) = sd.get(&full) else {
            let some: Vec<&str> = sd.keys().take(3).map(String::as_str).collect();
            bail!(
                "state dict has no key {full:?} (expected shape {shape:?}); its {} keys: {}, …",
                sd.len(),
                some.join(", ")
            )
        };
        if t.shape != shape {
            bail!(
                "state dict key {full:?} has shape {:?}, expected {shape:?}",
                t.shape
            );
        }
        if !t.is_float() {
            bail!(
                "state dict key {full:?} holds {} values, expected floating point",
                t.dtype
            );
        }
        Ok(Some(t))
    }

    /// The shape of `key` in the state dict (`None` for random weights or an absent key).
    pub fn shape(&self, key: &str) -> Option<&'a [usize]> {
        let Params::Loaded { sd, prefix } = self else {
            return None;
        };
        sd.get(&format!("{prefix}{key}"))
            .map(|t| t.shape.as_slice())
    }

    /// Whether the state dict has `key` (always false for random weights).
    pub fn has(&self, key: &str) -> bool {
        matches!(self, Params::Loaded { sd, prefix } if sd.contains_key(&format!("{prefix}{key}")))
    }

    /// Convolution `key.weight` `[out, in/group, k, k]` (+ `key.bias` when `bias`).
    pub fn conv(
        &mut self,
        key: &str,
        out: usize,
        inp: usize,
        k: usize,
        group: usize,
        bias: bool,
    ) -> Result<Conv2d> {
        let shape = [out, inp / group.max(1), k, k];
        if let Params::Random(rng) = self {
            let mut c = Conv2d::he(rng, out, inp, k, group);
            c.bias = bias.then(|| vec![0.0; out]);
            return Ok(c);
        }
        let w = self
            .tensor(&format!("{key}.weight"), &shape)?
            .map(|t| t.data.clone())
            .unwrap_or_default();
        let b = if bias {
            Some(
                self.tensor(&format!("{key}.bias"), &[out])?
                    .map(|t| t.data.clone())
                    .unwrap_or_default(),
            )
        } else {
            None
        };
        Conv2d::new(shape, w, b)
    }

    /// Batch norm `key.{weight,bias,running_mean,running_var}` over `c` channels.
    pub fn bn(&mut self, key: &str, c: usize, eps: f32) -> Result<BatchNorm> {
        if let Params::Random(_) = self {
            return Ok(BatchNorm::identity(c, eps));
        }
        let get = |s: &str| -> Result<Vec<f32>> {
            Ok(self
                .tensor(&format!("{key}.{s}"), &[c])?
                .map(|t| t.data.clone())
                .unwrap_or_default())
        };
        Ok(BatchNorm {
            gamma: get("weight")?,
            beta: get("bias")?,
            mean: get("running_mean")?,
            var: get("running_var")?,
            eps,
        })
    }

    /// Linear layer `key.weight` `[out, inp]` + `key.bias` (random: He weights, zero bias).
    pub fn linear(&mut self, key: &str, out: usize, inp: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        if let Params::Random(rng) = self {
            let std = (2.0 / inp as f32).sqrt();
            return Ok((
                (0..out * inp).map(|_| rng.normal() * std).collect(),
                vec![0.0; out],
            ));
        }
        let w = self
            .tensor(&format!("{key}.weight"), &[out, inp])?
            .map(|t| t.data.clone())
            .unwrap_or_default();
        let b = self
            .tensor(&format!("{key}.bias"), &[out])?
            .map(|t| t.data.clone())
            .unwrap_or_default();
        Ok((w, b))
    }
}
