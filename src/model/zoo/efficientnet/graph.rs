//! The network: its stages as read from the state dict, the cut, and the ONNX graph.

use super::{BN_EPS, STAGE_STRIDES};
use crate::model::onnx_build::{Builder, ConvSpec, InputShape};
use crate::model::pth::StateDict;
use crate::model::zoo::Params;
use anyhow::{bail, Context, Result};

/// One stage of inverted-residual blocks, as found in the state dict.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Stage {
    /// Stage index 0–6.
    pub index: usize,
    /// Indices of its blocks in `_blocks.N`.
    pub blocks: std::ops::Range<usize>,
    /// Output channels.
    pub channels: usize,
    /// Total stride of its output.
    pub stride: usize,
}

/// Where the network ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cut {
    /// After stage N (a feature map).
    Stage(usize),
    /// After the 1280-channel head convolution (a feature map at stride 32).
    Head,
    /// The whole classifier: global pooling + `_fc`, 1000 ImageNet logits (a descriptor).
    Logits,
}

#[derive(Debug, Clone)]
pub(super) struct Block {
    pub(super) c_in: usize,
    pub(super) c_mid: usize,
    pub(super) c_out: usize,
    pub(super) kernel: usize,
    pub(super) expand: bool,
}

pub(super) fn blocks(sd: &StateDict) -> Result<Vec<Block>> {
    let shape = |k: &str| sd.get(k).map(|t| t.shape.clone());
    let dim0 = |k: &str| sd.get(k).and_then(|t| t.shape.first().copied());
    let stem = shape("_conv_stem.weight")
        .context("state dict has no _conv_stem.weight: not an efficientnet_pytorch checkpoint")?;
    let mut c_in = stem.first().copied().unwrap_or_default();
    let mut out = Vec::new();
    while let Some(dw) = shape(&format!("_blocks.{}._depthwise_conv.weight", out.len())) {
        let i = out.len();
        let [c_mid, 1, kernel, k2] = dw[..] else {
            bail!("_blocks.{i}._depthwise_conv.weight has shape {dw:?}, expected [C, 1, k, k]")
        };
        if kernel != k2 || kernel == 0 || c_mid == 0 {
            bail!("_blocks.{i}._depthwise_conv.weight has an empty or non-square kernel: {dw:?}");
        }
        let expand = sd.contains_key(&format!("_blocks.{i}._expand_conv.weight"));
        let proj_key = format!("_blocks.{i}._project_conv.weight");
        let c_out = dim0(&proj_key).with_context(|| format!("state dict has no {proj_key}"))?;
        if !expand && c_mid != c_in {
            bail!("block {i} has no expansion but {c_mid} depthwise channels for {c_in} inputs");
        }
        if sd
            .keys()
            .any(|k| k.starts_with(&format!("_blocks.{i}._se_")))
        {
            bail!("block {i} has squeeze-excite weights: a full EfficientNet, not a Lite one");
        }
        out.push(Block {
            c_in,
            c_mid,
            c_out,
            kernel,
            expand,
        });
        c_in = c_out;
    }
    if out.is_empty() {
        bail!("state dict has no _blocks.0._depthwise_conv.weight: not an EfficientNet checkpoint");
    }
    Ok(out)
}

/// The seven stages of the state dict's block list.
pub fn stages(sd: &StateDict) -> Result<Vec<Stage>> {
    let blocks = blocks(sd)?;
    let mut stages: Vec<Stage> = Vec::new();
    let mut stride = 2; // the stem
    for (i, b) in blocks.iter().enumerate() {
        match stages.last_mut() {
            Some(s) if b.c_in == b.c_out && b.c_out == s.channels => s.blocks.end = i + 1,
            _ => {
                let index = stages.len();
                let Some(&s) = STAGE_STRIDES.get(index) else {
                    bail!("block {i} starts an eighth stage: not EfficientNet-Lite")
                };
                stride *= s;
                stages.push(Stage {
                    index,
                    blocks: i..i + 1,
                    channels: b.c_out,
                    stride,
                });
            }
        }
    }
    if stages.len() != STAGE_STRIDES.len() {
        bail!(
            "found {} stages of blocks, EfficientNet-Lite has {}",
            stages.len(),
            STAGE_STRIDES.len()
        );
    }
    Ok(stages)
}

/// Parses `--cut`: a stage index, a stage's channel count, `head` or `logits`.
pub fn parse_cut(s: &str, stages: &[Stage]) -> Result<Cut> {
    let found = match s.trim().to_ascii_lowercase().as_str() {
        "head" => Some(Cut::Head),
        "logits" | "full" => Some(Cut::Logits),
        t => t
            .strip_prefix("stage")
            .unwrap_or(t)
            .parse::<usize>()
            .ok()
            .and_then(|n| {
                stages
                    .iter()
                    .find(|st| st.index == n)
                    .or_else(|| stages.iter().find(|st| st.channels == n))
                    .map(|st| Cut::Stage(st.index))
            }),
    };
    found.ok_or_else(|| {
        let list: Vec<String> = stages
            .iter()
            .map(|st| format!("{} ({} ch, stride {})", st.index, st.channels, st.stride))
            .collect();
        let list = list.join(", ");
        anyhow::anyhow!(
            "bad --cut {s:?}: use a stage index or its channel count — {list} — \
             or head (1280 ch, stride 32) or logits"
        )
    })
}

/// Builds EfficientNet-Lite from an `efficientnet_pytorch` state dict, ending at `cut`, for
/// a `size` (height, width) input. Returns the graph, output channels and total stride
/// (`None` for logits).
pub fn build_efficientnet_lite(
    sd: &StateDict,
    cut: Cut,
    size: (usize, usize),
) -> Result<(tract_onnx::pb::ModelProto, usize, Option<usize>)> {
    let blocks = blocks(sd)?;
    let stages = stages(sd)?;
    let last_block = match cut {
        Cut::Stage(n) => {
            stages
                .get(n)
                .with_context(|| format!("no stage {n}"))?
                .blocks
                .end
        }
        Cut::Head | Cut::Logits => blocks.len(),
    };
    let mut p = Params::Loaded {
        sd,
        prefix: String::new(),
    };
    let mut b = Builder::new(
        "efficientnet-lite",
        InputShape::nchw(None, 3, Some(size.0), Some(size.1)),
    );
    let c_stem = blocks[0].c_in;
    let stem = p.conv("_conv_stem", c_stem, 3, 3, 1, false)?;
    let bn = p.bn("_bn0", c_stem, BN_EPS)?;
    let input = b.input_name();
    let x = b.conv_bn("_conv_stem", &input, &stem, &bn, &ConvSpec::same(3, 2))?;
    let mut x = b.relu6(&x);
    for st in &stages {
        for i in st.blocks.clone().filter(|&i| i < last_block) {
            let bl = &blocks[i];
            let stride = if i == st.blocks.start {
                STAGE_STRIDES[st.index]
            } else {
                1
            };
            let key = |s: &str| format!("_blocks.{i}.{s}");
            let mut y = x.clone();
            if bl.expand {
                let conv = p.conv(&key("_expand_conv"), bl.c_mid, bl.c_in, 1, 1, false)?;
                let bn = p.bn(&key("_bn0"), bl.c_mid, BN_EPS)?;
                y = b.conv_bn(&key("_expand_conv"), &y, &conv, &bn, &ConvSpec::same(1, 1))?;
                y = b.relu6(&y);
            }
            let conv = p.conv(
                &key("_depthwise_conv"),
                bl.c_mid,
                bl.c_mid,
                bl.kernel,
                bl.c_mid,
                false,
            )?;
            let bn = p.bn(&key("_bn1"), bl.c_mid, BN_EPS)?;
            let spec = ConvSpec::same(bl.kernel, stride).groups(bl.c_mid);
            y = b.conv_bn(&key("_depthwise_conv"), &y, &conv, &bn, &spec)?;
            y = b.relu6(&y);
            let conv = p.conv(&key("_project_conv"), bl.c_out, bl.c_mid, 1, 1, false)?;
            let bn = p.bn(&key("_bn2"), bl.c_out, BN_EPS)?;
            y = b.conv_bn(&key("_project_conv"), &y, &conv, &bn, &ConvSpec::same(1, 1))?;
            x = if stride == 1 && bl.c_in == bl.c_out {
                b.add(&y, &x)
            } else {
                y
            };
        }
    }
    let (channels, stride) = match cut {
        Cut::Stage(n) => (stages[n].channels, Some(stages[n].stride)),
        Cut::Head | Cut::Logits => {
            let c_last = blocks.last().map(|bl| bl.c_out).unwrap_or_default();
            let c_head = sd
                .get("_conv_head.weight")
                .and_then(|t| t.shape.first().copied());
            let c_head = c_head.context("state dict has no _conv_head.weight")?;
            let conv = p.conv("_conv_head", c_head, c_last, 1, 1, false)?;
            let bn = p.bn("_bn1", c_head, BN_EPS)?;
            let y = b.conv_bn("_conv_head", &x, &conv, &bn, &ConvSpec::same(1, 1))?;
            x = b.relu6(&y);
            (c_head, stages.last().map(|s| s.stride))
        }
    };
    if cut == Cut::Logits {
        let classes = sd.get("_fc.weight").and_then(|t| t.shape.first().copied());
        let classes = classes.context("state dict has no _fc.weight")?;
        let (w, bias) = p.linear("_fc", classes, channels)?;
        let pooled = b.global_avg_pool(&x);
        let flat = b.flatten(&pooled);
        let y = b.linear("_fc", &flat, w, bias, [classes, channels]);
        b.output_2d(&y, Some(classes));
        return Ok((b.finish(), classes, None));
    }
    b.output(&x, Some(channels));
    Ok((b.finish(), channels, stride))
}
