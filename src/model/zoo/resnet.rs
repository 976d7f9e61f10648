//! torchvision ResNet-18/50/101 (v1.5: the stride of a bottleneck is on its 3×3 conv) cut
//! after `layer3` (conv4_x, stride 16) or `layer4` (conv5_x, stride 32), as in the deep
//! visual geo-localization benchmark, and as MixVPR and BoQ (after `layer3`, 1024 channels)
//! and CosPlace and EigenPlaces (after `layer4`, 2048) use ResNet-50. Batch norms are folded
//! into the convolutions. The widths are torchvision's (64 after the stem), or a loaded
//! checkpoint's `conv1.weight` output count with the same ratios, so that a narrow test
//! model of the same names loads (`tests/fixtures/zoo/resnet50_w32.pth`).

use super::{BuiltModel, Params};
use crate::model::onnx_build::{Builder, ConvSpec, InputShape, Padding};
use crate::model::{ModelCard, OutputKind, Preprocess};
use anyhow::{bail, Result};

/// torchvision's batch norm epsilon.
const BN_EPS: f32 = 1e-5;

/// Blocks per layer for a ResNet depth, and whether it uses bottleneck blocks.
pub fn resnet_layers(depth: usize) -> Result<([usize; 4], bool)> {
    Ok(match depth {
        18 => ([2, 2, 2, 2], false),
        34 => ([3, 4, 6, 3], false),
        50 => ([3, 4, 6, 3], true),
        101 => ([3, 4, 23, 3], true),
        152 => ([3, 8, 36, 3], true),
        other => bail!("unsupported ResNet depth {other} (18, 34, 50, 101 or 152)"),
    })
}

/// Output channels of a ResNet cut after layer3 (`conv5 == false`) or layer4.
pub fn resnet_channels(depth: usize, conv5: bool) -> Result<usize> {
    let (_, bottleneck) = resnet_layers(depth)?;
    Ok(if conv5 { 512 } else { 256 } * if bottleneck { 4 } else { 1 })
}

/// conv + folded bn (+ relu), reading `conv_key.weight` and `bn_key.*`.
#[allow(clippy::too_many_arguments)]
fn conv_bn(
    b: &mut Builder,
    p: &mut Params,
    x: &str,
    (conv_key, bn_key): (&str, &str),
    (inp, out): (usize, usize),
    spec: ConvSpec,
    relu: bool,
    gamma_scale: f32,
) -> Result<String> {
    let conv = p.conv(conv_key, out, inp, spec.kernel, 1, false)?;
    let mut bn = p.bn(bn_key, out, BN_EPS)?;
    if gamma_scale != 1.0 {
        bn.gamma.iter_mut().for_each(|g| *g *= gamma_scale);
    }
    let y = b.conv_bn(conv_key, x, &conv, &bn, &spec)?;
    Ok(if relu { b.relu(&y) } else { y })
}

/// Builds ResNet-`depth` at `size` (height, width). With random weights the last batch norm
/// of every residual branch gets γ = 0.5, so that activations stay in a moderate range
/// through deep stacks (pretrained weights are used as they are).
pub fn build_resnet(
    p: &mut Params,
    depth: usize,
    conv5: bool,
    size: (usize, usize),
) -> Result<BuiltModel> {
    let (blocks, bottleneck) = resnet_layers(depth)?;
    let stem = match p.shape("conv1.weight") {
        Some(&[c, ..]) if c > 0 => c,
        _ => 64,
    };
    let branch_gamma = if matches!(p, Params::Random(_)) {
        0.5
    } else {
        1.0
    };
    let mut b = Builder::new(
        "resnet",
        InputShape::nchw(None, 3, Some(size.0), Some(size.1)),
    );
    let x = b.input_name();
    let x = conv_bn(
        &mut b,
        p,
        &x,
        ("conv1", "bn1"),
        (3, stem),
        ConvSpec::new(7, 2, 3),
        true,
        1.0,
    )?;
    let mut x = b.max_pool(&x, 3, 2, Padding::Explicit([1; 4]));
    let expansion = if bottleneck { 4 } else { 1 };
    let mut inplanes = stem;
    let layers = if conv5 { 4 } else { 3 };
    for (l, &n) in blocks.iter().enumerate().take(layers) {
        let planes = stem << l;
        for i in 0..n {
            let stride = if i == 0 && l > 0 { 2 } else { 1 };
            let pre = format!("layer{}.{i}", l + 1);
            let k = |s: &str| format!("{pre}.{s}");
            let identity = if stride != 1 || inplanes != planes * expansion {
                let keys = (k("downsample.0"), k("downsample.1"));
                let spec = ConvSpec::new(1, stride, 0);
                conv_bn(
                    &mut b,
                    p,
                    &x,
                    (&keys.0, &keys.1),
                    (inplanes, planes * expansion),
                    spec,
                    false,
                    1.0,
                )?
            } else {
                x.clone()
            };
            let shape = BlockShape {
                pre: &pre,
                inplanes,
                planes,
                stride,
            };
            let y = branch(&mut b, p, &x, &shape, bottleneck, branch_gamma)?;
            let sum = b.add(&y, &identity);
            x = b.relu(&sum);
            inplanes = planes * expansion;
        }
    }
    b.output(&x, Some(inplanes));
    let card = ModelCard {
        name: format!("resnet{depth}-conv{}", if conv5 { 5 } else { 4 }),
        preprocess: Preprocess {
            height: size.0,
            width: size.1,
            ..Default::default()
        },
        output: OutputKind::FeatureMap,
        channels: Some(inplanes),
        stride: Some(if conv5 { 32 } else { 16 }),
        provenance: None,
        weights_sha256: None,
        transformer: None,
    };
    Ok(BuiltModel {
        model: b.finish(),
        card,
    })
}

/// Where one residual block sits: its key prefix (`layer2.0`), input channels, planes and
/// stride.
struct BlockShape<'a> {
    pre: &'a str,
    inplanes: usize,
    planes: usize,
    stride: usize,
}

/// The residual branch of block `s` on `x`: bottleneck (1×1, 3×3, 1×1 to 4·planes) or basic
/// (3×3, 3×3), its last batch norm's γ scaled by `branch_gamma`.
fn branch(
    b: &mut Builder,
    p: &mut Params,
    x: &str,
    s: &BlockShape,
    bottleneck: bool,
    branch_gamma: f32,
) -> Result<String> {
    let k = |n: &str| format!("{}.{n}", s.pre);
    let (inplanes, planes, stride) = (s.inplanes, s.planes, s.stride);
    if bottleneck {
        let y = conv_bn(
            b,
            p,
            x,
            (&k("conv1"), &k("bn1")),
            (inplanes, planes),
            ConvSpec::new(1, 1, 0),
            true,
            1.0,
        )?;
        let y = conv_bn(
            b,
            p,
            &y,
            (&k("conv2"), &k("bn2")),
            (planes, planes),
            ConvSpec::new(3, stride, 1),
            true,
            1.0,
        )?;
        let spec = ConvSpec::new(1, 1, 0);
        conv_bn(
            b,
            p,
            &y,
            (&k("conv3"), &k("bn3")),
            (planes, planes * 4),
            spec,
            false,
            branch_gamma,
        )
    } else {
        let y = conv_bn(
            b,
            p,
            x,
            (&k("conv1"), &k("bn1")),
            (inplanes, planes),
            ConvSpec::new(3, stride, 1),
            true,
            1.0,
        )?;
        conv_bn(
            b,
            p,
            &y,
            (&k("conv2"), &k("bn2")),
            (planes, planes),
            ConvSpec::new(3, 1, 1),
            false,
            branch_gamma,
        )
    }
}

#[cfg(test)]
#[path = "resnet_tests.rs"]
mod tests;
