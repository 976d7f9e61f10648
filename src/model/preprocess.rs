//! How an image becomes a network input, and the sidecar (`model.json` next to
//! `model.onnx`) that records it together with what the network outputs.

use anyhow::{bail, Context, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub use super::fit::Fit;

named_enum! {
    /// Channel order the network expects.
    #[derive(Default)]
    ChannelOrder("channel order") {
        /// Red, green, blue (torchvision, timm).
        #[default]
        Rgb = "rgb",
        /// Blue, green, red (Caffe-era models).
        Bgr = "bgr",
    }
}

/// ImageNet statistics, the torchvision default.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet statistics, the torchvision default.
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Resize + normalisation: pixels are scaled to [0, 1], then `(x - mean) / std` per channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Preprocess {
    /// Network input height in pixels.
    pub height: usize,
    /// Network input width in pixels.
    pub width: usize,
    /// Per-channel mean, in the model's channel order.
    pub mean: [f32; 3],
    /// Per-channel standard deviation, in the model's channel order.
    pub std: [f32; 3],
    /// Channel order of the input tensor.
    #[serde(default)]
    pub channel_order: ChannelOrder,
    /// How an image reaches `height × width` (older sidecars: a plain resize).
    #[serde(default)]
    pub fit: Fit,
}

impl Default for Preprocess {
    fn default() -> Self {
        Preprocess {
            height: 480,
            width: 640,
            mean: IMAGENET_MEAN,
            std: IMAGENET_STD,
            channel_order: ChannelOrder::Rgb,
            fit: Fit::Resize,
        }
    }
}

/// Largest accepted network input side: beyond this a typo (e.g. 48000) would exhaust memory.
pub const MAX_INPUT_SIDE: usize = 8192;

impl Preprocess {
    /// Checks sizes and statistics, so that a bad sidecar or flag fails before any work.
    pub fn validate(&self) -> Result<()> {
        if self.height == 0
            || self.width == 0
            || self.height > MAX_INPUT_SIDE
            || self.width > MAX_INPUT_SIDE
        {
            bail!(
                "input size {}×{} is out of range (1..={MAX_INPUT_SIDE} per side)",
                self.height,
                self.width
            );
        }
        if self.std.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            bail!("std {:?} must be finite and > 0", self.std);
        }
        if self.mean.iter().any(|m| !m.is_finite()) {
            bail!("mean {:?} must be finite", self.mean);
        }
        self.fit.validate(self.height, self.width)
    }

    /// Number of floats of one preprocessed image (3×H×W).
    pub fn input_len(&self) -> usize {
        3 * self.height * self.width
    }

    /// The largest size an image passes through on its way to the input (the rounding
    /// fit's first resize may be larger): what a decoder may reduce a large photo to.
    pub fn largest_size(&self) -> (usize, usize) {
        let (h, w) = self.fit.source_size(self.height, self.width);
        (h.max(self.height), w.max(self.width))
    }

    /// `img` at the input size, reached as [`Self::fit`] says (a borrow when it is already).
    pub fn fit_image<'a>(&self, img: &'a RgbImage) -> std::borrow::Cow<'a, RgbImage> {
        self.fit.apply(img, self.height, self.width)
    }

    /// Resizes as [`Self::fit`] says ([`super::resize::resize_rgb`]: bilinear with
    /// antialiasing, like PIL) unless already at size, and writes the normalised planar CHW
    /// tensor into `out` (length [`Self::input_len`]).
    pub fn write_tensor(&self, img: &RgbImage, out: &mut [f32]) {
        let img = self.fit_image(img);
        let hw = self.height * self.width;
        let src_channel = |c: usize| match self.channel_order {
            ChannelOrder::Rgb => c,
            ChannelOrder::Bgr => 2 - c,
        };
        for (i, px) in img.pixels().enumerate() {
            for c in 0..3 {
                let v = px.0[src_channel(c)] as f32 / 255.0;
                out[c * hw + i] = (v - self.mean[c]) / self.std[c];
            }
        }
    }
}

named_enum! {
    /// What the network's output is.
    #[derive(Default)]
    OutputKind("model output") {
        /// `N×C×H×W` local features, aggregated by vgloc.
        #[default]
        FeatureMap = "feature_map",
        /// `N×D` global descriptors (aggregation is inside the model).
        Descriptor = "descriptor",
    }
}

/// The sidecar written next to a model: how to feed it, what it returns, where it came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelCard {
    /// Short model name (used in logs, metrics and reports).
    pub name: String,
    /// Input preparation.
    pub preprocess: Preprocess,
    /// Output kind.
    #[serde(default)]
    pub output: OutputKind,
    /// Output channels (feature maps) or descriptor dimension, when known.
    #[serde(default)]
    pub channels: Option<usize>,
    /// Total stride of the feature map, when known.
    #[serde(default)]
    pub stride: Option<usize>,
    /// Where the weights came from (package and version, "random weights, seed N", ...).
    #[serde(default)]
    pub provenance: Option<String>,
    /// SHA-256 of the weights file the model was built from.
    #[serde(default)]
    pub weights_sha256: Option<String>,
    /// A transformer backbone's run layout (per-frame tokens, or whole clips of F frames);
    /// `None` for a backbone fed and read as a CNN (older sidecars have no such field). The
    /// sidecar calls it `clip`.
    #[serde(rename = "clip", default, skip_serializing_if = "Option::is_none")]
    pub transformer: Option<super::transformer::TransformerSpec>,
}

impl ModelCard {
    /// The sidecar path for a model: `dir/name.onnx` → `dir/name.json`.
    pub fn sidecar_path(onnx_path: &Path) -> PathBuf {
        onnx_path.with_extension("json")
    }

    /// Reads the sidecar next to `onnx_path`, or `None` if there is none.
    pub fn load_for(onnx_path: &Path) -> Result<Option<ModelCard>> {
        let path = Self::sidecar_path(onnx_path);
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        Self::parse(&text)
            .map(Some)
            .with_context(|| format!("model sidecar {}", path.display()))
    }

    /// Parses and validates a sidecar's JSON text (what [`Self::load_for`] reads).
    pub fn parse(text: &str) -> Result<ModelCard> {
        let card: ModelCard = serde_json::from_str(text).context("parsing the JSON")?;
        card.preprocess.validate()?;
        if let Some(t) = &card.transformer {
            t.validate()?;
        }
        Ok(card)
    }

    /// Writes this card as the sidecar of `onnx_path`.
    pub fn save(&self, onnx_path: &Path) -> Result<()> {
        let path = Self::sidecar_path(onnx_path);
        let text = serde_json::to_string_pretty(self)?;
        std::fs::write(&path, text + "\n").with_context(|| format!("writing {}", path.display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tensor_is_planar_normalised_and_respects_channel_order() {
        let mut img = RgbImage::new(2, 1);
        img.put_pixel(0, 0, image::Rgb([255, 0, 51]));
        img.put_pixel(1, 0, image::Rgb([0, 255, 102]));
        let mut p = Preprocess {
            height: 1,
            width: 2,
            mean: [0.5; 3],
            std: [0.5; 3],
            ..Default::default()
        };
        let mut t = vec![0.0; p.input_len()];
        p.write_tensor(&img, &mut t);
        // R plane, G plane, B plane; (v/255 - 0.5) / 0.5.
        let expect = [1.0, -1.0, -1.0, 1.0, -0.6, -0.2];
        for (a, b) in t.iter().zip(expect) {
            assert!((a - b).abs() < 1e-6, "{t:?}");
        }
        p.channel_order = ChannelOrder::Bgr;
        p.write_tensor(&img, &mut t);
        assert!(
            (t[0] - -0.6).abs() < 1e-6 && (t[4] - 1.0).abs() < 1e-6,
            "{t:?}"
        );
    }

    #[test]
    fn validation_names_the_problem() {
        let p = Preprocess {
            height: 0,
            ..Default::default()
        };
        assert!(p
            .validate()
            .unwrap_err()
            .to_string()
            .contains("out of range"));
        let p = Preprocess {
            std: [0.0, 1.0, 1.0],
            ..Default::default()
        };
        assert!(p.validate().unwrap_err().to_string().contains("std"));
        assert!("xyz".parse::<ChannelOrder>().is_err());
    }
}
