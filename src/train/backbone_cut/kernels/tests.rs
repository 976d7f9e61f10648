//! The engine's own candle operations (depthwise convolution, clamp, bias) against candle's
//! general ones, and their gradients against central finite differences.

use candle_core::{DType, Device, Tensor, Var};

use super::bias::bias_add;
use super::clamp::clamp;
use super::depthwise::depthwise_conv;
use crate::rng::Rng;

fn random(shape: &[usize], seed: u64) -> Tensor {
    let mut rng = Rng::new(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f64> = (0..n)
        .map(|_| f64::from(rng.range_f32(-1.0, 1.0)))
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f64> {
    t.flatten_all()
        .unwrap()
        .to_dtype(DType::F64)
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

/// The gradient of `Σ f(inputs) · r` for each input, from the engine and from central
/// differences in f64; they must agree to 1e-6.
fn check_gradients(inputs: &[Tensor], f: impl Fn(&[Tensor]) -> Tensor) {
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| Var::from_tensor(t).unwrap())
        .collect();
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let out = f(&ts);
    let r = random(out.dims(), 99);
    let loss = |ts: &[Tensor]| -> f64 {
        (f(ts) * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let grads = (out * &r).unwrap().sum_all().unwrap().backward().unwrap();
    for (k, var) in vars.iter().enumerate() {
        let engine = values(grads.get(var).expect("every input gets a gradient"));
        let base = values(&inputs[k]);
        let numeric: Vec<f64> = (0..base.len())
            .map(|i| {
                let moved = |d: f64| {
                    let mut v = base.clone();
                    v[i] += d;
                    let mut ts = inputs.to_vec();
                    ts[k] = Tensor::from_vec(v, inputs[k].dims(), &Device::Cpu).unwrap();
                    loss(&ts)
                };
                (moved(1e-5) - moved(-1e-5)) / 2e-5
            })
            .collect();
        assert!(
            max_diff(&engine, &numeric) < 1e-6,
            "input {k}: engine {engine:?} vs numeric {numeric:?}"
        );
    }
}

/// candle's grouped convolution of channels-last `x`, zero-padded by `pads` (top, left,
/// bottom, right), with `taps` (kh·kw×C).
fn grouped_reference(
    x: &Tensor,
    taps: &Tensor,
    kernel: [usize; 2],
    stride: usize,
    [t, l, b, r]: [usize; 4],
) -> Tensor {
    let c = x.dim(3).unwrap();
    let weight = taps
        .t()
        .unwrap()
        .reshape((c, 1, kernel[0], kernel[1]))
        .unwrap();
    let padded = x
        .pad_with_zeros(1, t, b)
        .unwrap()
        .pad_with_zeros(2, l, r)
        .unwrap();
    padded
        .permute((0, 3, 1, 2))
        .unwrap()
        .contiguous()
        .unwrap()
        .conv2d(&weight, 0, stride, 1, c)
        .unwrap()
        .permute((0, 2, 3, 1))
        .unwrap()
}

/// Kernel, stride, padding: symmetric, none, SAME_UPPER-like (after only), uneven.
const DEPTHWISE_CASES: [([usize; 2], usize, [usize; 4]); 4] = [
    ([5, 5], 1, [2, 2, 2, 2]),
    ([3, 3], 2, [0, 0, 0, 0]),
    ([3, 3], 2, [0, 0, 1, 1]),
    ([3, 5], 1, [1, 2, 0, 1]),
];

#[test]
fn depthwise_equals_candles_grouped_convolution() {
    for (kernel, stride, pads) in DEPTHWISE_CASES {
        // Windows that reach the last row and column at every stride used here.
        let x = random(&[2, 9, 11, 3], 1);
        let taps = random(&[kernel[0] * kernel[1], 3], 2);
        let ours = depthwise_conv(&x, &taps, kernel, stride, pads).unwrap();
        let theirs = grouped_reference(&x, &taps, kernel, stride, pads);
        assert_eq!(
            ours.dims(),
            theirs.dims(),
            "{kernel:?} stride {stride} pads {pads:?}"
        );
        assert!(max_diff(&values(&ours), &values(&theirs)) < 1e-12);
        let ours32 = depthwise_conv(
            &x.to_dtype(DType::F32).unwrap(),
            &taps.to_dtype(DType::F32).unwrap(),
            kernel,
            stride,
            pads,
        )
        .unwrap();
        assert!(max_diff(&values(&ours32), &values(&theirs)) < 1e-5);
    }
}

#[test]
fn depthwise_gradients_match_central_finite_differences() {
    for (kernel, stride, pads) in DEPTHWISE_CASES {
        let x = random(&[2, 7, 8, 2], 3);
        let taps = random(&[kernel[0] * kernel[1], 2], 4);
        check_gradients(&[x, taps], |t| {
            depthwise_conv(&t[0], &t[1], kernel, stride, pads).unwrap()
        });
    }
}

#[test]
fn depthwise_refuses_taps_that_do_not_fit() {
    let x = random(&[1, 4, 4, 3], 5);
    for (taps, kernel, stride) in [
        (random(&[9, 2], 6), [3, 3], 1),
        (random(&[9, 3], 6), [3, 5], 1),
        (random(&[25, 3], 6), [5, 5], 1),
        (random(&[9, 3], 6), [3, 3], 0),
    ] {
        let err = depthwise_conv(&x, &taps, kernel, stride, [0; 4]).unwrap_err();
        assert!(err.to_string().contains("depthwise convolution"), "{err}");
    }
}

#[test]
fn clamp_equals_candles_clamp_and_passes_gradient_strictly_inside() {
    let x = Tensor::new(&[-1.0f64, 0.0, 0.5, 5.9, 6.0, 7.5], &Device::Cpu).unwrap();
    let y = clamp(&x, 0.0, 6.0).unwrap();
    assert_eq!(values(&y), values(&x.clamp(0.0, 6.0).unwrap()));
    let var = Var::from_tensor(&x).unwrap();
    let g = clamp(var.as_tensor(), 0.0, 6.0)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    // PyTorch's hardtanh: the gradient flows where lo < x < hi, not at the bounds.
    assert_eq!(values(g.get(&var).unwrap()), [0.0, 0.0, 1.0, 1.0, 0.0, 0.0]);
    let relu = clamp(&x, 0.0, f32::INFINITY).unwrap();
    assert_eq!(values(&relu), values(&x.relu().unwrap()));
}

#[test]
fn bias_add_equals_broadcast_add_and_its_gradients_match() {
    let x = random(&[3, 4, 5, 6], 7);
    let b = random(&[6], 8);
    let ours = bias_add(&x, &b).unwrap();
    assert!(max_diff(&values(&ours), &values(&x.broadcast_add(&b).unwrap())) < 1e-15);
    check_gradients(&[x, b], |t| bias_add(&t[0], &t[1]).unwrap());
    let err = bias_add(&random(&[2, 3], 9), &random(&[2], 9)).unwrap_err();
    assert!(err.to_string().contains("bias"), "{err}");
}
