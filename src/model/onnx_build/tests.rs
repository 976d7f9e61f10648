use super::*;

#[test]
fn batch_norm_folds_into_weights_and_bias() {
    let mut c = Conv2d::new([2, 1, 1, 1], vec![2.0, 3.0], Some(vec![1.0, 0.0])).unwrap();
    let bn = BatchNorm {
        gamma: vec![2.0, 1.0],
        beta: vec![0.5, -1.0],
        mean: vec![1.0, 2.0],
        var: vec![4.0, 1.0],
        eps: 0.0,
    };
    c.fold_bn(&bn).unwrap();
    // y = (w x + b - mean) / sqrt(var) * gamma + beta
    assert_eq!(c.weight, [2.0, 3.0]);
    assert_eq!(c.bias.unwrap(), [0.5, -3.0]);
    assert!(Conv2d::new([2, 1, 1, 1], vec![0.0; 3], None).is_err());
}

#[test]
fn relu6_bounds_are_shared_and_output_is_renamed() {
    let mut b = Builder::new("t", InputShape::nchw(None, 3, Some(4), Some(4)));
    let x = b.input_name();
    let y = b.relu6(&x);
    let y = b.relu6(&y);
    b.output(&y, Some(3));
    let g = b.finish().graph.unwrap();
    assert_eq!(g.initializer.len(), 2);
    assert_eq!(g.node[1].output, ["output"]);
    assert_eq!(g.output[0].name, "output");
}
