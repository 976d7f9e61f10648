//! A backbone tail in the engine against tract on the same ONNX graph, the exported model,
//! the errors of a bad cut, and every tail gradient against central finite differences.

use candle_core::{DType, Device, Tensor};
use tract_onnx::prelude::*;

use super::graph::forward;
use crate::model::onnx_build::{BatchNorm, Builder, Conv2d, ConvSpec, InputShape, Padding};
use crate::rng::Rng;
use crate::train::backbone_cut::{export, split, Op, Tail};
use crate::trainable::graph::Vars;

const SHAPE: [usize; 4] = [2, 4, 6, 7];

fn conv(rng: &mut Rng, out: usize, inp: usize, k: usize, group: usize, bias: bool) -> Conv2d {
    let mut c = Conv2d::he(rng, out, inp, k, group);
    if bias {
        c.bias = Some((0..out).map(|_| rng.range_f32(0.0, 0.3)).collect());
    }
    c
}

/// stem (prefix) → cut → 1×1 + ReLU6 → depthwise 3×3 → BatchNorm → ReLU → 1×1 → + cut →
/// 3×3 stride 2 SAME_UPPER (asymmetric padding) → 3×3 stride 2 padding 1 → 2×2 max pool:
/// every kind of tail operator ([`every_operator_kind_is_in_the_test_tail`]).
fn model() -> tract_onnx::pb::ModelProto {
    let mut rng = Rng::new(11);
    let mut b = Builder::new("t", InputShape::nchw(None, 4, Some(6), Some(7)));
    let x = b.input_name();
    let stem = b.conv(
        "stem",
        &x,
        &conv(&mut rng, 8, 4, 3, 1, true),
        &ConvSpec::new(3, 1, 1),
    );
    let cut = b.relu6(&stem);
    let y = b.conv(
        "expand",
        &cut,
        &conv(&mut rng, 12, 8, 1, 1, true),
        &ConvSpec::new(1, 1, 0),
    );
    let y = b.relu6(&y);
    let dw = conv(&mut rng, 12, 12, 3, 12, false);
    let y = b.conv("dw", &y, &dw, &ConvSpec::new(3, 1, 1).groups(12));
    let bn = BatchNorm {
        gamma: (0..12).map(|_| rng.range_f32(0.5, 1.5)).collect(),
        beta: (0..12).map(|_| rng.range_f32(0.0, 0.5)).collect(),
        mean: (0..12).map(|_| rng.range_f32(-0.2, 0.2)).collect(),
        var: (0..12).map(|_| rng.range_f32(0.5, 2.0)).collect(),
        eps: 1e-5,
    };
    let y = b.batch_norm("bn", &y, &bn);
    let y = b.relu(&y);
    let y = b.conv(
        "project",
        &y,
        &conv(&mut rng, 8, 12, 1, 1, true),
        &ConvSpec::new(1, 1, 0),
    );
    let y = b.add(&y, &cut);
    let y = b.conv(
        "down",
        &y,
        &conv(&mut rng, 6, 8, 3, 1, true),
        &ConvSpec::same(3, 2),
    );
    // 3×4 padded to 5×6: the windows reach every row but not the last column (candle's
    // convolution backward got the input gradient's width wrong there).
    let y = b.conv(
        "down2",
        &y,
        &conv(&mut rng, 6, 6, 3, 1, true),
        &ConvSpec::new(3, 2, 1),
    );
    let y = b.max_pool(&y, 2, 2, Padding::Valid);
    b.output(&y, Some(6));
    b.finish()
}

/// The test tail has a node of every [`Op`] variant, so that the parity and gradient tests
/// cover them all (a new variant does not compile here until it is counted).
#[test]
fn every_operator_kind_is_in_the_test_tail() {
    let m = model();
    let (_, tail) = split(&m, &cut_name(&m)).unwrap();
    let mut seen = [false; 6];
    for n in &tail.nodes {
        let i = match n.op {
            Op::Conv { .. } => 0,
            Op::Relu => 1,
            Op::Clip { .. } => 2,
            Op::Add => 3,
            Op::BatchNorm { .. } => 4,
            Op::MaxPool { .. } => 5,
        };
        seen[i] = true;
    }
    assert!(seen.iter().all(|&s| s), "operator kinds seen: {seen:?}");
}

fn input() -> Vec<f32> {
    let mut rng = Rng::new(5);
    (0..SHAPE.iter().product())
        .map(|_| rng.range_f32(-1.0, 1.0))
        .collect()
}

fn tract_run(m: &tract_onnx::pb::ModelProto, x: &[f32]) -> (Vec<usize>, Vec<f32>) {
    let plan = tract_onnx::onnx()
        .model_for_proto_model(m)
        .unwrap()
        .with_input_fact(0, f32::fact(SHAPE).into())
        .unwrap()
        .into_optimized()
        .unwrap()
        .into_runnable()
        .unwrap();
    let t = tract_ndarray::Array4::from_shape_vec(SHAPE, x.to_vec()).unwrap();
    let out = plan.run(tvec![Tensor4::from(t).into_tvalue()]).unwrap();
    let v = out[0].to_plain_array_view::<f32>().unwrap();
    (v.shape().to_vec(), v.iter().copied().collect())
}

type Tensor4 = tract_onnx::prelude::Tensor;

fn cut_name(m: &tract_onnx::pb::ModelProto) -> String {
    let g = m.graph.as_ref().unwrap();
    g.node
        .iter()
        .find(|n| n.name.starts_with("expand"))
        .unwrap()
        .name
        .clone()
}

fn engine(tail: &Tail, values: &[f32], cut: &[f32], dims: &[usize]) -> Vec<f32> {
    let vars = Vars::of_tensors("tail", params(tail, values, DType::F32)).unwrap();
    let x = Tensor::from_slice(cut, dims, &Device::Cpu).unwrap();
    forward(tail, &vars, &x)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

/// The tail's parameters at `values`, by name, as tensors of `dtype`.
fn params(tail: &Tail, values: &[f32], dtype: DType) -> Vec<(String, Tensor)> {
    tail.split_values(values)
        .unwrap()
        .into_iter()
        .map(|(p, now)| {
            let t = Tensor::from_slice(now, p.shape.as_slice(), &Device::Cpu)
                .unwrap()
                .to_dtype(dtype)
                .unwrap();
            (p.name.clone(), t)
        })
        .collect()
}

fn max_rel(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
        / scale
}

#[test]
fn prefix_then_engine_tail_equals_the_whole_model_and_its_export() {
    let m = model();
    let x = input();
    let (prefix, tail) = split(&m, &cut_name(&m)).unwrap();
    assert_eq!(tail.nodes.len(), 10);
    let (cut_dims, cut) = tract_run(&prefix, &x);
    let (out_dims, want) = tract_run(&m, &x);
    assert_eq!(out_dims, [2, 6, 1, 1]);
    let got = engine(&tail, &tail.initial(), &cut, &cut_dims);
    assert!(
        max_rel(&got, &want) < 1e-4,
        "engine vs tract {}",
        max_rel(&got, &want)
    );
    // Other values, written into the model: tract on the export agrees with the engine.
    let moved: Vec<f32> = tail
        .initial()
        .iter()
        .enumerate()
        .map(|(i, v)| v * (1.0 + 0.01 * (i % 7) as f32))
        .collect();
    let (_, exported) = tract_run(&export(&m, &tail, &moved).unwrap(), &x);
    let got = engine(&tail, &moved, &cut, &cut_dims);
    assert!(
        max_rel(&got, &exported) < 1e-4,
        "export {}",
        max_rel(&got, &exported)
    );
    assert!(
        max_rel(&exported, &want) > 1e-3,
        "the export did not change the model"
    );
}

#[test]
fn a_bad_cut_says_what_is_wrong() {
    let m = model();
    let e = split(&m, "nope").unwrap_err().to_string();
    assert!(
        e.contains("no node named \"nope\"") && e.contains("down2"),
        "{e}"
    );
    // A cut inside the block: the residual reads the block's input from the prefix.
    let g = m.graph.as_ref().unwrap();
    let dw = g
        .node
        .iter()
        .find(|n| n.name.starts_with("dw"))
        .unwrap()
        .name
        .clone();
    let e = format!("{:#}", split(&m, &dw).unwrap_err());
    assert!(e.contains("which the prefix computes"), "{e}");
    // An operator the engine cannot train is named.
    let mut b = Builder::new("t", InputShape::nchw(None, 4, Some(6), Some(5)));
    let x = b.input_name();
    let mut rng = Rng::new(1);
    let y = b.conv(
        "c",
        &x,
        &conv(&mut rng, 4, 4, 1, 1, false),
        &ConvSpec::new(1, 1, 0),
    );
    let y = b.global_avg_pool(&y);
    b.output(&y, Some(4));
    let m = b.finish();
    let c = m.graph.as_ref().unwrap().node[0].name.clone();
    let e = split(&m, &c).unwrap_err().to_string();
    assert!(
        e.contains("GlobalAveragePool") && e.contains("cannot train"),
        "{e}"
    );
    // A max pool whose windows overlap has no backward in the engine: refused at the cut,
    // not at the first training step.
    for (kernel, stride, padding) in [(3, 2, Padding::Valid), (2, 2, Padding::Explicit([1; 4]))] {
        let mut b = Builder::new("t", InputShape::nchw(None, 4, Some(6), Some(5)));
        let x = b.input_name();
        let y = b.conv(
            "c",
            &x,
            &conv(&mut rng, 4, 4, 1, 1, false),
            &ConvSpec::new(1, 1, 0),
        );
        let y = b.max_pool(&y, kernel, stride, padding);
        b.output(&y, Some(4));
        let m = b.finish();
        let c = m.graph.as_ref().unwrap().node[0].name.clone();
        let e = split(&m, &c).unwrap_err().to_string();
        assert!(
            e.contains(&format!("max pool of kernel {kernel} at stride {stride}"))
                && e.contains("cannot be trained"),
            "{e}"
        );
    }
}

/// Every tail parameter's f32 gradient against central differences of an f64 forward.
#[test]
fn every_tail_gradient_matches_central_finite_differences() {
    let m = model();
    let (prefix, tail) = split(&m, &cut_name(&m)).unwrap();
    let (dims, cut) = tract_run(&prefix, &input());
    let x = Tensor::from_slice(&cut, dims.as_slice(), &Device::Cpu).unwrap();
    let base = tail.initial();
    let mut rng = Rng::new(2);
    let (_, probe) = tract_run(&m, &input());
    let r: Vec<f32> = probe.iter().map(|_| rng.range_f32(-1.0, 1.0)).collect();
    let r32 = Tensor::from_slice(&r, (2, 6, 1, 1), &Device::Cpu).unwrap();
    let vars = Vars::of_tensors("tail", params(&tail, &base, DType::F32)).unwrap();
    let loss = (forward(&tail, &vars, &x).unwrap() * &r32)
        .unwrap()
        .sum_all()
        .unwrap();
    let grads = loss.backward().unwrap();
    let grad: Vec<f32> = vars
        .named()
        .iter()
        .flat_map(|(_, v)| {
            grads
                .get(v)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        })
        .collect();
    let (x64, r64) = (
        x.to_dtype(DType::F64).unwrap(),
        r32.to_dtype(DType::F64).unwrap(),
    );
    let f = |values: &[f32], i: usize, d: f64| -> f64 {
        let mut ps = params(&tail, values, DType::F64);
        // Move parameter i by d in f64.
        let (mut k, mut off) = (0, i);
        while off >= tail.params[k].init.len() {
            off -= tail.params[k].init.len();
            k += 1;
        }
        let mut v = ps[k].1.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        v[off] += d;
        ps[k].1 = Tensor::from_slice(&v, ps[k].1.shape(), &Device::Cpu).unwrap();
        let vars = Vars::of_tensors("tail", ps).unwrap();
        (forward(&tail, &vars, &x64).unwrap() * &r64)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let scale = grad.iter().fold(0.0f64, |m, g| m.max(f64::from(g.abs())));
    for (i, g) in grad.iter().enumerate() {
        let fd = (f(&base, i, 1e-4) - f(&base, i, -1e-4)) / 2e-4;
        let err = (fd - f64::from(*g)).abs();
        assert!(
            err <= 1e-2 * scale,
            "tail value {i}: finite difference {fd} vs engine {g}"
        );
    }
}
