//! Backbones: an ONNX network that turns a preprocessed image into a feature map
//! (C×H×W local features) or directly into a global descriptor.
//!
//! The engine sits behind the [`Backbone`] trait: [`runtime`] holds tract (built in) and
//! onnxruntime (opened at run time), and picks one.

pub mod fit;
pub mod info;
pub mod onnx_build;
pub mod preprocess;
pub mod pth;
pub mod resize;
pub mod runtime;
pub mod transformer;
pub mod zoo;

pub use fit::{Fit, FitChoice};
pub use preprocess::{ChannelOrder, ModelCard, OutputKind, Preprocess};
pub use runtime::{Backbone, BackboneOutput};
pub use transformer::{TransformerOutput, TransformerSpec};

/// Local features of one image, channel-major (`data[c * h * w + y * w + x]`), as an
/// ONNX `N×C×H×W` output is laid out for each batch item, and the image's global token
/// when the backbone gives one (DINOv2's class token, the model's second output
/// [`zoo::dinov2::CLS_OUTPUT`]): SALAD's head uses it as the original does.
///
/// The token travels with the map from the runtime to the heads of `index`, `eval` and
/// `serve` (every path through [`crate::query::Pipeline`]); it is not kept where maps are
/// stored or rebuilt: the training cache (so `vgloc train` refuses SALAD on such a
/// backbone), the maps joined for sequences, the locations sampled to fit NetVLAD.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureMap {
    /// Number of channels C (the local feature dimension).
    pub channels: usize,
    /// Height H in feature cells.
    pub height: usize,
    /// Width W in feature cells.
    pub width: usize,
    /// `C*H*W` values.
    pub data: Vec<f32>,
    /// The image's global token (C values), if the backbone gives one.
    pub token: Option<Vec<f32>>,
}

impl FeatureMap {
    /// Wraps `data`; fails if its length is not `c*h*w`.
    pub fn new(
        channels: usize,
        height: usize,
        width: usize,
        data: Vec<f32>,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(
            data.len() == channels * height * width,
            "feature map has {} values, expected {channels}×{height}×{width}",
            data.len()
        );
        Ok(FeatureMap {
            channels,
            height,
            width,
            data,
            token: None,
        })
    }

    /// The map with the global `token`, which must have one value per channel.
    pub fn with_token(mut self, token: Vec<f32>) -> anyhow::Result<Self> {
        anyhow::ensure!(
            token.len() == self.channels,
            "the class token has {} values, the map {} channels",
            token.len(),
            self.channels
        );
        self.token = Some(token);
        Ok(self)
    }

    /// Number of spatial locations H*W.
    pub fn locations(&self) -> usize {
        self.height * self.width
    }

    /// The C-dimensional local feature at spatial location `loc` (row-major y*W+x).
    pub fn local(&self, loc: usize) -> Vec<f32> {
        let hw = self.locations();
        (0..self.channels)
            .map(|c| self.data[c * hw + loc])
            .collect()
    }

    /// All local features as a row-major `(H*W)×C` matrix.
    pub fn locals_row_major(&self) -> Vec<f32> {
        let hw = self.locations();
        let mut out = vec![0.0; hw * self.channels];
        for c in 0..self.channels {
            for l in 0..hw {
                out[l * self.channels + c] = self.data[c * hw + l];
            }
        }
        out
    }
}
