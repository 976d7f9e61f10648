//! `vgloc train --augment` end to end on a tiny synthetic city with the `tiny` ONNX backbone:
//! augmented queries go through the backbone each step and the log says what that cost,
//! a flipped step uses the mirrored images' maps, a run is reproducible, augmenting changes
//! the run, and a bad spec is refused before anything is written. The transforms against
//! torchvision: src/train/augment/tests.rs.

use crate::common;

use common::{fails, fresh_dir, ok, tiny_training_setup, tmp, train_args, TRAIN_SMALL};
use std::path::{Path, PathBuf};

fn log_lines(head: &Path) -> Vec<serde_json::Value> {
    let mut name = head.file_name().unwrap().to_os_string();
    name.push(".log.jsonl");
    std::fs::read_to_string(head.with_file_name(name))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|v: &serde_json::Value| v.get("epoch").is_some())
        .collect()
}

fn losses(head: &Path) -> Vec<f64> {
    log_lines(head)
        .iter()
        .map(|l| l["loss"].as_f64().unwrap())
        .collect()
}

#[test]
fn augmented_training_runs_reproducibly_and_bad_specs_are_refused() {
    let root = fresh_dir(tmp("train-augment"));
    let (city, model) = tiny_training_setup(&root, "train,val");
    let run = |name: &str, extra: &[&str]| -> (PathBuf, String) {
        let head = root.join(format!("{name}.head.json"));
        let args = train_args(&model, &city, &head);
        let out = ok(&[
            &args[..],
            &["--aggregator", "netvlad"],
            &TRAIN_SMALL[..],
            extra,
        ]
        .concat());
        (head, out)
    };
    let spec = "brightness=0.4,contrast=0.5,saturation=0.5,hue=0.1,perspective=0.4,crop=0.3,\
                rotation=8,hflip=0.5";
    let (a, out) = run("aug-a", &["--augment", spec]);
    assert!(out.contains("2 epochs"), "{out}");
    let lines = log_lines(&a);
    assert_eq!(lines.len(), 2);
    for l in &lines {
        let took = l["augment_seconds"].as_f64().unwrap();
        assert!(took > 0.0 && took < l["seconds"].as_f64().unwrap(), "{l}");
    }
    // The same seed and spec: the same run, whatever the threads did.
    let (b, _) = run("aug-b", &["--augment", spec]);
    assert_eq!(losses(&a), losses(&b));
    // Augmenting changes what is trained on; a run without it is not moved by the code path.
    let (plain, _) = run("plain", &[]);
    let (plain2, _) = run("plain2", &["--augment", "hflip=0"]);
    assert_ne!(losses(&a), losses(&plain));
    assert_eq!(losses(&plain), losses(&plain2));
    assert!(log_lines(&plain)
        .iter()
        .all(|l| l["augment_seconds"] == 0.0));
    // Flips alone: no query goes through the backbone during the steps.
    let (flip, _) = run("flip", &["--augment", "hflip=1"]);
    assert_ne!(losses(&flip), losses(&plain));
    assert!(log_lines(&flip).iter().all(|l| l["augment_seconds"] == 0.0));
    for (bad, says) in [
        ("blur=2", "unknown transform `blur`"),
        ("hue=0.9", "at most 0.5"),
        ("crop", "not name=value"),
    ] {
        let head = root.join("bad.head.json");
        let e = fails(&[&train_args(&model, &city, &head)[..], &["--augment", bad]].concat());
        assert!(e.contains(says), "{bad}: {e}");
        assert!(!head.exists());
    }
}
