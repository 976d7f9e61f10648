//! Checks every trainable layer gets from its family's tests, which run them over every
//! variant of the family's enum: the graph equals the service's forward, and
//! [`Layer::params_mut`] lists the same tensors as [`Layer::params`], in the same order.

#[cfg(feature = "train")]
use super::Array;
use super::Layer;

/// Largest absolute difference of two equally long slices.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// The graph of `layer` on `x`, through variables built from its own parameters.
#[cfg(feature = "train")]
pub fn graph_output(layer: &dyn Layer, x: &Array) -> Array {
    use candle_core::{Device, Tensor};
    let vars = super::graph::Vars::new(&layer.label(), &layer.params()).expect("variables");
    let t = Tensor::from_slice(&x.data, x.shape.as_slice(), &Device::Cpu).expect("input");
    let y = layer.graph(&vars, &t).expect("the graph runs");
    let data = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    Array::new(y.dims(), data).unwrap()
}

/// Whether the graph of `layer` refuses `x`.
#[cfg(feature = "train")]
pub fn graph_fails(layer: &dyn Layer, x: &Array) -> bool {
    use candle_core::{Device, Tensor};
    let vars = super::graph::Vars::new(&layer.label(), &layer.params()).expect("variables");
    let t = Tensor::from_slice(&x.data, x.shape.as_slice(), &Device::Cpu).expect("input");
    layer.graph(&vars, &t).is_err()
}

/// The graph gives what the service's forward gives, within `tol`, of the same shape.
#[cfg(feature = "train")]
pub fn graph_equals_forward(layer: &dyn Layer, x: &Array, tol: f32) {
    let want = layer.forward_batch(x).expect("the forward runs");
    let got = graph_output(layer, x);
    assert_eq!(got.shape, want.shape, "{}: output shapes", layer.label());
    let err = max_abs_diff(&got.data, &want.data);
    assert!(err < tol, "{}: graph vs forward {err}", layer.label());
}

/// `params_mut` covers `params`, tensor for tensor: each value written through the flat
/// setter is read back at its place, and a vector of another length is refused.
pub fn params_round_trip(layer: &mut dyn Layer) {
    let label = layer.label();
    let sizes: Vec<usize> = layer.params().iter().map(|p| p.values.len()).collect();
    let muts: Vec<usize> = layer.params_mut().iter().map(|p| p.len()).collect();
    assert_eq!(sizes, muts, "{label}: params and params_mut disagree");
    for p in layer.params() {
        let n: usize = p.shape.iter().product();
        assert_eq!(n, p.values.len(), "{label}: {} shape vs values", p.name);
    }
    let mut names: Vec<String> = layer.params().into_iter().map(|p| p.name).collect();
    names.sort();
    names.dedup();
    assert_eq!(names.len(), sizes.len(), "{label}: parameter names repeat");
    let marked: Vec<f32> = (0..sizes.iter().sum::<usize>())
        .map(|i| i as f32 * 0.001)
        .collect();
    layer.set_flat_params(&marked).unwrap();
    assert_eq!(layer.flat_params(), marked, "{label}: set then read");
    assert!(
        layer
            .set_flat_params(&marked[..marked.len().saturating_sub(1)])
            .is_err()
            || marked.is_empty()
    );
}
