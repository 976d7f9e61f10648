//! SALAD and DINOv2's class token in `vgloc train`: the training cache keeps no token, so
//! a SALAD head trained there would learn on the map's mean and be served on the class
//! token; training SALAD on a backbone with the `cls` output is refused, naming the fix.

use crate::common;

use common::{fails, ok, s, tmp, train_args, TRAIN_SMALL};

#[test]
fn salad_on_a_backbone_with_the_class_token_is_refused() {
    let root = tmp("salad-token");
    let city = root.join("city");
    let size = ["--size", "56", "84", "--splits", "train,val,test"];
    ok(&[&["synth", "--out", s(&city), "--places", "12"][..], &size].concat());
    let models = root.join("models");
    ok(&[
        "models",
        "build",
        "dinov2-vits14",
        "--width",
        "32",
        "--heads",
        "2",
        "--blocks",
        "1",
        "--resize",
        "56",
        "84",
        "--dinov2-output",
        "both",
        "--out",
        s(&models),
    ]);
    let model = models.join("dinov2-vits14.onnx");
    let head = root.join("salad.head.json");
    let salad = [
        "--aggregator",
        "salad",
        "--salad-cluster-dim",
        "8",
        "--salad-hidden",
        "16",
    ];
    let e = fails(&[&train_args(&model, &city, &head)[..], &salad, &TRAIN_SMALL].concat());
    assert!(
        e.contains("SALAD takes DINOv2's class token") && e.contains("--dinov2-output patches"),
        "{e}"
    );
    assert!(!head.exists());
}
