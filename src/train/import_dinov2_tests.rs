//! `models import boq-dinov2|boq-resnet50|salad|megaloc` refusing what is not the method's
//! file, from the parity checkpoints of `bench/parity/methods.py`
//! (`tests/fixtures/methods/`): another method's file, a truncated one, a missing, an extra
//! or a mis-shaped tensor, each an error naming the tensor (and the shapes) with nothing
//! written; and the geometry read from the tensors.

use super::geometry;
use crate::model::pth::checkpoint_tests::state_dict_zip;
use crate::model::pth::load_checkpoint;
use crate::train::import_method::*;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/methods")
        .join(name)
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vgloc-import2-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// `file`'s float tensors, `edit` applied (drop one: return `None`), as a Lightning-style
/// zip under `wrapper`.
fn edited(
    file: &str,
    wrapper: &str,
    edit: impl Fn(&str, Vec<usize>, Vec<f32>) -> Option<(Vec<usize>, Vec<f32>)>,
) -> Vec<u8> {
    let sd = load_checkpoint(&fixture(file)).unwrap();
    let tensors: Vec<_> = sd
        .iter()
        .filter(|(_, t)| t.is_float())
        .filter_map(|(k, t)| {
            let (s, v) = edit(k, t.shape.clone(), t.data.clone())?;
            Some((k.clone(), s, v))
        })
        .collect();
    state_dict_zip(&tensors, wrapper)
}

/// Imports `bytes` written as `name` as `method`; the error, with nothing written.
fn refused(d: &Path, method: Method, name: &str, bytes: &[u8]) -> String {
    let weights = d.join(name);
    std::fs::write(&weights, bytes).unwrap();
    let opts = MethodOptions {
        size: Some((56, 56)),
        heads: method.is_dinov2().then_some(2),
    };
    let out = d.join("out");
    let e = match import_method_with(method, &weights, opts) {
        Ok(i) => i.save(&out).map(|_| ()).unwrap_err(),
        Err(e) => e,
    };
    assert!(!out.exists(), "{name}: something was written");
    format!("{e:#}")
}

#[test]
fn the_geometry_is_read_from_the_tensors() {
    let sd = load_checkpoint(&fixture("salad.ckpt")).unwrap();
    let (arch, t) = geometry(&sd, "backbone.model.", Some(2)).unwrap();
    assert_eq!(arch.name(), "dinov2-vitb14");
    assert_eq!((t.width, t.blocks, t.heads), (Some(32), Some(2), Some(2)));
    // 32 wide: one head per 64 channels gives none, so the heads must be given.
    let e = geometry(&sd, "backbone.model.", None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("is 32 wide") && e.contains("give the attention heads"),
        "{e}"
    );
    let e = geometry(&sd, "backbone.", None).unwrap_err().to_string();
    assert!(e.contains("no backbone.patch_embed.proj.weight"), "{e}");
}

#[test]
fn files_of_other_methods_and_truncated_files_are_refused() {
    let d = dir("other");
    let salad = std::fs::read(fixture("salad.ckpt")).unwrap();
    let e = refused(&d, Method::Megaloc, "salad.ckpt", &salad);
    assert!(
        e.contains("not a checkpoint of megaloc: it has no backbone.patch_embed.proj.weight"),
        "{e}"
    );
    let boq = std::fs::read(fixture("boq_dinov2.pth")).unwrap();
    let e = refused(&d, Method::Salad, "boq.pth", &boq);
    assert!(e.contains("not a checkpoint of salad"), "{e}");
    let e = refused(&d, Method::BoqResnet50, "boq.pth", &boq);
    assert!(e.contains("it has no backbone.net.0.weight"), "{e}");
    // The heads are DINOv2's: a ResNet-50 method refuses them.
    let opts = MethodOptions {
        size: None,
        heads: Some(2),
    };
    let e = import_method_with(Method::BoqResnet50, &fixture("boq_resnet50.pth"), opts);
    let e = e.err().unwrap().to_string();
    assert!(e.contains("--heads applies to the DINOv2 methods"), "{e}");
    let e = refused(&d, Method::Salad, "cut.ckpt", &salad[..salad.len() / 2]);
    assert!(e.contains("cut.ckpt") && e.contains("truncated"), "{e}");
    let mega = std::fs::read(fixture("megaloc.safetensors")).unwrap();
    let e = refused(
        &d,
        Method::Megaloc,
        "cut.safetensors",
        &mega[..mega.len() - 100],
    );
    assert!(e.contains("cut.safetensors"), "{e}");
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn missing_extra_and_mis_shaped_tensors_are_named() {
    let d = dir("tensors");
    let drop = |name: &'static str| move |k: &str, s, v| (k != name).then_some((s, v));
    let bytes = edited("salad.ckpt", "state_dict", drop("aggregator.score.3.bias"));
    let e = refused(&d, Method::Salad, "a.ckpt", &bytes);
    assert!(e.contains("no tensor score.3.bias ([8])"), "{e}");
    let name = "backbone.model.blocks.1.attn.proj.weight";
    let bytes = edited("salad.ckpt", "state_dict", drop(name));
    let e = refused(&d, Method::Salad, "b.ckpt", &bytes);
    assert!(e.contains(&format!("missing {name} [32, 32]")), "{e}");
    let bytes = edited("salad.ckpt", "state_dict", |k, s, v| {
        Some(match k {
            "aggregator.token_features.0.weight" => (vec![512, 16], v[..512 * 16].to_vec()),
            _ => (s, v),
        })
    });
    let e = refused(&d, Method::Salad, "c.ckpt", &bytes);
    assert!(
        e.contains("token_features.0.weight is [512, 16] in the weights, [512, 32] in the head"),
        "{e}"
    );
    let bytes = edited("boq_dinov2.pth", "", |k, s, v| {
        Some(match k {
            "backbone.dino.blocks.0.mlp.fc1.weight" => (vec![64, 32], v[..64 * 32].to_vec()),
            _ => (s, v),
        })
    });
    let e = refused(&d, Method::BoqDinov2, "d.pth", &bytes);
    assert!(
        e.contains("backbone.dino.blocks.0.mlp.fc1.weight is [64, 32], expected [128, 32]"),
        "{e}"
    );
    // A second BoQ block's norm without the rest of the block.
    let mut t = load_checkpoint(&fixture("boq_resnet50.pth")).unwrap();
    t.retain(|_, v| v.is_float());
    let mut tensors: Vec<_> = (t.into_iter()).map(|(k, v)| (k, v.shape, v.data)).collect();
    tensors.push((
        "aggregator.boqs.1.norm_out.weight".into(),
        vec![64],
        vec![1.0; 64],
    ));
    let e = refused(
        &d,
        Method::BoqResnet50,
        "e.pth",
        &state_dict_zip(&tensors, ""),
    );
    assert!(
        e.contains("boqs.1.norm_out.weight [64] the head does not"),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&d);
}
