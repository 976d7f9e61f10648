//! torchvision VGG-16 convolutional features (`features.*`) as the deep visual
//! geo-localization benchmark uses them: `features[:-2]`, i.e. 13 conv 3×3 with four max
//! pools, without the last ReLU and max pool — a 512-channel feature map at stride 16.

use super::{BuiltModel, Params};
use crate::model::onnx_build::{Builder, ConvSpec, InputShape, Padding};
use crate::model::{ModelCard, OutputKind, Preprocess};
use anyhow::Result;

/// torchvision's configuration "D": channel counts, `0` = max pool.
const VGG16_CFG: [usize; 18] = [
    64, 64, 0, 128, 128, 0, 256, 256, 256, 0, 512, 512, 512, 0, 512, 512, 512, 0,
];

/// Builds VGG-16 features at `size` (height, width); the `features.N` keys of a torchvision
/// state dict keep their indices (a ReLU or pool occupies the other indices).
pub fn build_vgg16(p: &mut Params, size: (usize, usize)) -> Result<BuiltModel> {
    let mut b = Builder::new(
        "vgg16",
        InputShape::nchw(None, 3, Some(size.0), Some(size.1)),
    );
    let mut x = b.input_name();
    let mut c_in = 3;
    let mut index = 0;
    // The final max pool (and the ReLU before it) are dropped.
    for (i, &c) in VGG16_CFG[..VGG16_CFG.len() - 1].iter().enumerate() {
        if c == 0 {
            x = b.max_pool(&x, 2, 2, Padding::Valid);
            index += 1;
        } else {
            let key = format!("features.{index}");
            let conv = p.conv(&key, c, c_in, 3, 1, true)?;
            x = b.conv(&key, &x, &conv, &ConvSpec::new(3, 1, 1));
            if i + 2 < VGG16_CFG.len() {
                x = b.relu(&x);
            }
            index += 2;
            c_in = c;
        }
    }
    b.output(&x, Some(c_in));
    let card = ModelCard {
        name: "vgg16".into(),
        preprocess: Preprocess {
            height: size.0,
            width: size.1,
            ..Default::default()
        },
        output: OutputKind::FeatureMap,
        channels: Some(c_in),
        stride: Some(16),
        provenance: None,
        weights_sha256: None,
        transformer: None,
    };
    Ok(BuiltModel {
        model: b.finish(),
        card,
    })
}
