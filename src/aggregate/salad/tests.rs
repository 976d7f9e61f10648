//! SALAD's training dropout.
use super::*;
use crate::trainable::graph::Vars;
use candle_core::{Device, Tensor};

fn graph(s: &Salad, vars: Vars, x: &Tensor) -> Vec<f32> {
    let y = s.graph(&vars, x).unwrap();
    y.flatten_all().unwrap().to_vec1().unwrap()
}

#[test]
fn dropout_acts_in_training_steps_only() {
    let s = Salad::example(5);
    let data: Vec<f32> = (0..2 * 5 * 12)
        .map(|i| ((i * 7) % 11) as f32 * 0.1)
        .collect();
    let x = Tensor::from_vec(data, (2, 5, 3, 4), &Device::Cpu).unwrap();
    let vars = || Vars::new("salad", &s.params()).unwrap();
    let eval = graph(&s, vars(), &x);
    let a = graph(&s, vars().training(1), &x);
    let b = graph(&s, vars().training(1), &x);
    let c = graph(&s, vars().training(2), &x);
    assert_eq!(a, b, "one seed, one mask");
    assert_ne!(a, eval, "dropout 0.3 changed nothing in training");
    assert_ne!(a, c, "the seed changes nothing");
    let mut none = s.clone();
    none.dropout = 0.0;
    assert_eq!(graph(&none, vars().training(1), &x), eval);
    // The mask: about 30 % zeros, the rest scaled by 1 / 0.7.
    let ones = Tensor::ones((100, 100), candle_core::DType::F32, &Device::Cpu).unwrap();
    let m: Vec<f32> = (vars().training(3).dropout(&ones, 0.3).unwrap())
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let zeros = m.iter().filter(|&&v| v == 0.0).count();
    assert!((2700..3300).contains(&zeros), "{zeros} zeros of 10000");
    assert!(m.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.7).abs() < 1e-6));
    assert!(Salad::new(
        5,
        SaladShape {
            dropout: 1.0,
            ..SaladShape::default()
        },
        1
    )
    .is_err());
}
