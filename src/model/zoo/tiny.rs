//! `tiny`: a small random-weights CNN (four 3×3 stride-2 convolutions + ReLU,
//! 3→16→32→64→64 channels, total stride 16) for tests, demos and smoke runs.

use super::BuiltModel;
use crate::model::onnx_build::{Builder, Conv2d, ConvSpec, InputShape};
use crate::model::{ModelCard, OutputKind, Preprocess};
use crate::rng::Rng;
use tract_onnx::pb::ModelProto;

/// Output channels of the four layers.
pub const TINY_CHANNELS: [usize; 4] = [16, 32, 64, 64];
/// Total stride of the output feature map.
pub const TINY_STRIDE: usize = 16;
/// Default input size (height, width).
pub const TINY_SIZE: (usize, usize) = (120, 160);

/// The graph of `tiny` for a fixed `height`×`width` input (symbolic batch), He-initialised
/// from `seed` (biases uniform in ±0.1 so that they are exercised too).
pub fn tiny_builder(seed: u64, height: usize, width: usize) -> Builder {
    let mut rng = Rng::new(seed);
    let mut b = Builder::new("tiny", InputShape::nchw(None, 3, Some(height), Some(width)));
    let mut x = b.input_name();
    let mut c_in = 3;
    for (i, &c) in TINY_CHANNELS.iter().enumerate() {
        let mut conv = Conv2d::he(&mut rng, c, c_in, 3, 1);
        conv.bias = Some((0..c).map(|_| rng.range_f32(-0.1, 0.1)).collect());
        x = b.conv(
            &format!("conv{}", i + 1),
            &x,
            &conv,
            &ConvSpec::new(3, 2, 1),
        );
        x = b.relu(&x);
        c_in = c;
    }
    b.output(&x, Some(c_in));
    b
}

/// `tiny` at its default 120×160 input.
pub fn build_tiny(seed: u64) -> ModelProto {
    tiny_builder(seed, TINY_SIZE.0, TINY_SIZE.1).finish()
}

/// `tiny` with its sidecar: ImageNet mean/std, RGB, a 64-channel stride-16 feature map.
pub fn tiny_model(seed: u64, height: usize, width: usize) -> BuiltModel {
    let card = ModelCard {
        name: "tiny".into(),
        preprocess: Preprocess {
            height,
            width,
            ..Default::default()
        },
        output: OutputKind::FeatureMap,
        channels: Some(TINY_CHANNELS[3]),
        stride: Some(TINY_STRIDE),
        provenance: Some(format!("random weights, seed {seed}")),
        weights_sha256: None,
        transformer: None,
    };
    BuiltModel {
        model: tiny_builder(seed, height, width).finish(),
        card,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiny_is_deterministic_and_has_four_convs() {
        let a = build_tiny(3);
        assert_eq!(a, build_tiny(3));
        assert_ne!(a, build_tiny(4));
        let g = a.graph.unwrap();
        assert_eq!(g.node.iter().filter(|n| n.op_type == "Conv").count(), 4);
        assert_eq!(g.output[0].name, "output");
    }
}
