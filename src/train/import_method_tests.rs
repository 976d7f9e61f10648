//! `models import` on files written here from the narrow ResNet-50 of
//! `bench/parity/resnet50.py` (`tests/fixtures/zoo/resnet50_w32.pth`) under each method's
//! names, with a head beside it: imports that work, and bad files refused by name with
//! nothing written.

use super::*;
use crate::model::pth::checkpoint_tests::state_dict_zip;

/// The narrow ResNet-50 of `bench/parity/resnet50.py` (64 channels after layer4) under
/// CosPlace's names, with a GeM-FC of `fc` = (out, in) beside it; `drop`: a name left out.
fn cosplace_file(fc: (usize, usize), drop: &str) -> Vec<u8> {
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/zoo/resnet50_w32.pth"
    );
    let sd = load_checkpoint(Path::new(fixture)).unwrap();
    let children = [
        "conv1", "bn1", "relu", "maxpool", "layer1", "layer2", "layer3", "layer4",
    ];
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = sd
        .iter()
        .filter(|(k, t)| t.is_float() && !k.ends_with("num_batches_tracked"))
        .map(|(k, t)| {
            let (head, tail) = k.split_once('.').unwrap();
            let i = children.iter().position(|c| *c == head).unwrap();
            (
                format!("backbone.{i}.{tail}"),
                t.shape.clone(),
                t.data.clone(),
            )
        })
        .collect();
    tensors.push(("aggregation.1.p".into(), vec![1], vec![3.0]));
    tensors.push((
        "aggregation.3.weight".into(),
        vec![fc.0, fc.1],
        vec![0.01; fc.0 * fc.1],
    ));
    tensors.push(("aggregation.3.bias".into(), vec![fc.0], vec![0.0; fc.0]));
    tensors.retain(|(k, ..)| k != drop);
    state_dict_zip(&tensors, "")
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("vgloc-import-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn a_cosplace_checkpoint_becomes_a_backbone_and_a_gem_fc_head() {
    let d = dir("ok");
    let weights = d.join("cosplace.pth");
    std::fs::write(&weights, cosplace_file((8, 64), "")).unwrap();
    let imported = import_method(Method::Cosplace, &weights, Some((64, 96))).unwrap();
    let out = d.join("out");
    let (model, head) = imported.save(&out).unwrap();
    assert_eq!(model, out.join("cosplace-resnet50.onnx"));
    let head = HeadFile::load(&head).unwrap();
    let Aggregator::Gem(g) = &head.aggregator else {
        panic!("not GeM")
    };
    assert_eq!(
        (g.p, g.fc.as_ref().map(|f| (f.out_dim, f.in_dim))),
        (3.0, Some((8, 64)))
    );
    assert_eq!(head.channels, 64);
    let card = crate::model::ModelCard::load_for(&model).unwrap().unwrap();
    assert_eq!((card.preprocess.height, card.preprocess.width), (64, 96));
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bad_checkpoints_are_refused_by_name_and_nothing_is_written() {
    let d = dir("bad");
    let out = d.join("out");
    let full = cosplace_file((8, 64), "");
    let cases: [(&str, Vec<u8>, &str); 4] = [
        // Another method's file: MixVPR's names.
        (
            "mixvpr.ckpt",
            state_dict_zip(
                &[("backbone.model.conv1.weight".into(), vec![1], vec![0.0])],
                "state_dict",
            ),
            "not a checkpoint of cosplace: it has no backbone.0.weight, aggregation.1.p",
        ),
        (
            "truncated.pth",
            full[..full.len() / 2].to_vec(),
            "truncated",
        ),
        (
            "fc.pth",
            cosplace_file((8, 63), ""),
            "aggregation.3.weight has shape [8, 63], but the backbone gives 64 channels",
        ),
        (
            "missing.pth",
            cosplace_file((8, 64), "backbone.6.0.conv2.weight"),
            "layer3.0.conv2.weight",
        ),
    ];
    for (name, bytes, want) in cases {
        let weights = d.join(name);
        std::fs::write(&weights, bytes).unwrap();
        let e = match import_method(Method::Cosplace, &weights, Some((64, 96))) {
            Ok(i) => i.save(&out).map(|_| ()).unwrap_err(),
            Err(e) => e,
        };
        let e = format!("{e:#}");
        assert!(e.contains(want) && e.contains(name), "{name}: {e}");
        assert!(!out.exists(), "{name}: something was written");
    }
    let _ = std::fs::remove_dir_all(&d);
}

/// A tensor of `shape` with distinct small values starting at `at`.
fn ramp(name: &str, shape: &[usize], at: f32) -> (String, Vec<usize>, Vec<f32>) {
    let n = shape.iter().product();
    let v = (0..n).map(|i| at + i as f32 * 1e-3).collect();
    (format!("aggregator.{name}"), shape.to_vec(), v)
}

/// The narrow ResNet-50 under MixVPR's names (no layer4: 32 channels), in a Lightning
/// checkpoint, with a MixVPR head of 2 mixers for 4×6 maps (a 64×96 input), 8 × 2 out;
/// `extra`: tensors added.
fn mixvpr_file(extra: &[(String, Vec<usize>, Vec<f32>)]) -> Vec<u8> {
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/zoo/resnet50_w32.pth"
    );
    let sd = load_checkpoint(Path::new(fixture)).unwrap();
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = sd
        .iter()
        .filter(|(k, t)| t.is_float() && !k.starts_with("layer4."))
        .filter(|(k, _)| !k.ends_with("num_batches_tracked"))
        .map(|(k, t)| {
            (
                format!("backbone.model.{k}"),
                t.shape.clone(),
                t.data.clone(),
            )
        })
        .collect();
    let hw = 24;
    for i in 0..2 {
        let at = i as f32;
        tensors.push(ramp(&format!("mix.{i}.mix.0.weight"), &[hw], 1.0 + at));
        tensors.push(ramp(&format!("mix.{i}.mix.0.bias"), &[hw], at));
        for l in [1, 3] {
            tensors.push(ramp(&format!("mix.{i}.mix.{l}.weight"), &[hw, hw], at));
            tensors.push(ramp(&format!("mix.{i}.mix.{l}.bias"), &[hw], at));
        }
    }
    tensors.push(ramp("channel_proj.weight", &[8, 32], 0.5));
    tensors.push(ramp("channel_proj.bias", &[8], 0.0));
    tensors.push(ramp("row_proj.weight", &[2, hw], 0.25));
    tensors.push(ramp("row_proj.bias", &[2], 0.0));
    tensors.extend(extra.iter().cloned());
    state_dict_zip(&tensors, "state_dict")
}

#[test]
fn a_mixvpr_checkpoint_becomes_a_layer3_backbone_and_its_head() {
    let d = dir("mixvpr");
    let weights = d.join("mixvpr.ckpt");
    std::fs::write(&weights, mixvpr_file(&[])).unwrap();
    let imported = import_method(Method::Mixvpr, &weights, Some((64, 96))).unwrap();
    let (model, head) = imported.save(&d.join("out")).unwrap();
    assert_eq!(model.file_name().unwrap(), "mixvpr-resnet50.onnx");
    let head = HeadFile::load(&head).unwrap();
    let Aggregator::Mixvpr(m) = &head.aggregator else {
        panic!("not MixVPR")
    };
    assert_eq!((m.in_h, m.in_w, m.mix.len(), head.channels), (4, 6, 2, 32));
    assert_eq!(m.channel_proj.weight, ramp("", &[8, 32], 0.5).2);
    assert_eq!(m.mix[1].fc2.bias, ramp("", &[24], 1.0).2);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn mixvpr_files_that_do_not_fit_are_refused_by_name() {
    let d = dir("mixvpr-bad");
    let out = d.join("out");
    let weights = d.join("mixvpr.ckpt");
    std::fs::write(&weights, mixvpr_file(&[])).unwrap();
    // At 96×96 the maps are 6×6: the row projection was made for 24 locations.
    let e = format!(
        "{:#}",
        import_method(Method::Mixvpr, &weights, Some((96, 96)))
            .err()
            .unwrap()
    );
    assert!(
        e.contains("aggregator.row_proj.weight has shape [2, 24]") && e.contains("6×6 = 36"),
        "{e}"
    );
    let extra = d.join("extra.ckpt");
    std::fs::write(
        &extra,
        mixvpr_file(&[ramp("mix.2.mix.1.weight", &[3], 0.0)]),
    )
    .unwrap();
    let e = format!(
        "{:#}",
        import_method(Method::Mixvpr, &extra, Some((64, 96)))
            .err()
            .unwrap()
    );
    assert!(
        e.contains("aggregator.mix.2.mix.1.weight is not a tensor of MixVPR's head"),
        "{e}"
    );
    // A CosPlace file is not MixVPR's, and the other way round.
    let cos = d.join("cosplace.pth");
    std::fs::write(&cos, cosplace_file((8, 64), "")).unwrap();
    let e = format!(
        "{:#}",
        import_method(Method::Mixvpr, &cos, None).err().unwrap()
    );
    assert!(
        e.contains("not a checkpoint of mixvpr: it has no backbone.model.conv1.weight"),
        "{e}"
    );
    let e = format!(
        "{:#}",
        import_method(Method::Eigenplaces, &weights, None)
            .err()
            .unwrap()
    );
    assert!(e.contains("not a checkpoint of eigenplaces"), "{e}");
    assert!(!out.exists());
    let _ = std::fs::remove_dir_all(&d);
}
