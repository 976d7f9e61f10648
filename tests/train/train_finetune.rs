//! Backbone fine-tuning end to end on a tiny synthetic city with the `tiny` ONNX backbone:
//! `vgloc train --train-from NODE` writes the fine-tuned model and its sidecar beside the
//! head, the head names it, `index` and `eval` take the pair, and `vgloc serve` answers
//! `/localize` with it. The engine's tail against tract: src/train/engine/tail_tests.rs.

use crate::common;

use common::child::ChildServer;
use common::http::localize_ok;
use common::{fails, fresh_dir, ok, s, tiny_training_setup, tmp, train_args, TRAIN_SMALL};
use vgloc::train::finetune::read_model;

#[test]
fn a_fine_tuned_backbone_trains_indexes_evaluates_and_serves() {
    let root = fresh_dir(tmp("train-finetune"));
    let (city, model) = tiny_training_setup(&root, "train,val,test");
    let graph = read_model(&model).unwrap().graph.unwrap();
    let conv4 = graph
        .node
        .iter()
        .find(|n| n.name.starts_with("conv4"))
        .unwrap()
        .name
        .clone();
    let head = root.join("ft.head.json");
    let args = train_args(&model, &city, &head);
    let train = [&args[..], &["--aggregator", "netvlad"], &TRAIN_SMALL[..]].concat();
    let out = ok(&[&train[..], &["--train-from", &conv4]].concat());
    assert!(out.contains("netvlad(k=4): 2 epochs"), "{out}");
    let backbone = root.join("ft.head.backbone.onnx");
    assert!(backbone.is_file() && root.join("ft.head.backbone.json").is_file());
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&head).unwrap()).unwrap();
    assert_eq!(file["backbone"], "ft.head.backbone.onnx");
    let sha = vgloc::model::zoo::sha256_file(&backbone).unwrap();
    assert_eq!(file["model_sha256"], sha.as_str());
    // The fine-tuned weights differ from the original ones; the graph is the same.
    let tuned = read_model(&backbone).unwrap().graph.unwrap();
    assert_eq!(tuned.node, graph.node);
    assert_ne!(tuned.initializer, graph.initializer);
    // The head goes with the fine-tuned model, not with the original.
    let db = root.join("ft.vgdb");
    let rest = ["--head", s(&head), "--database", s(&city), "--out", s(&db)];
    let e = fails(&[&["index", "--model", s(&model)][..], &rest].concat());
    assert!(e.contains("trained on the features of a model"), "{e}");
    ok(&[&["index", "--model", s(&backbone)][..], &rest].concat());
    assert!(ok(&["eval", "--db", s(&db), "--queries", s(&city)]).contains("R@1"));
    let server = ChildServer::start(&db, &[], &root.join("serve.log"));
    let query = std::fs::read_dir(city.join("images/test/queries"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "jpg"))
        .unwrap();
    let v = localize_ok(
        server.addr,
        "?k=3",
        "image/jpeg",
        &std::fs::read(query).unwrap(),
    );
    assert_eq!(v["candidates"].as_array().unwrap().len(), 3);
    // A node the engine cannot train from is refused with its name.
    let e = fails(&[&train[..], &["--train-from", "nope"]].concat());
    assert!(e.contains("no node named \"nope\""), "{e}");
}

#[test]
fn bench_train_times_steps_and_forward_passes_on_the_cut() {
    let root = fresh_dir(tmp("bench-train"));
    let models = root.join("models");
    ok(&["models", "build", "tiny", "--out", s(&models)]);
    let model = models.join("tiny.onnx");
    let graph = read_model(&model).unwrap().graph.unwrap();
    let conv4 = &graph
        .node
        .iter()
        .find(|n| n.name.starts_with("conv4"))
        .unwrap()
        .name;
    let args = [
        "bench",
        "train",
        "--model",
        s(&model),
        "--aggregator",
        "netvlad",
        "--clusters",
        "4",
        "--steps",
        "2",
        "--describe",
        "8",
    ];
    let out = ok(&[&args[..], &["--train-from", conv4]].concat());
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["from"], conv4.as_str());
    assert_eq!(v["maps_per_step"], 48);
    let params = v["params"].as_array().unwrap();
    assert!(
        params[0].as_u64().unwrap() > 0 && params[1].as_u64().unwrap() > 0,
        "{v}"
    );
    assert!(v["step_s"].as_f64().unwrap() > 0.0 && v["describe_s_per_map"].as_f64().unwrap() > 0.0);
    // The frozen backbone's own maps (no tail), and units of F = 3 frames through
    // non-local blocks: what one sequence triplet costs (Tables 6.7 / 6.8).
    let seq = [
        "--train-backbone",
        "none",
        "--seq-len",
        "3",
        "--seq-nonlocal",
        "2d",
    ];
    let out = ok(&[&args[..], &seq, &["--seq-nl-channels", "8"]].concat());
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["from"], "none (frozen backbone)");
    assert_eq!(v["frames"], 3);
    assert_eq!(v["maps_per_step"], 48 * 3);
    assert_eq!(v["params"][0], 0, "{v}");
    assert!(
        (v["sequence"].as_str().unwrap()).starts_with("seqvlad + non-local 2d"),
        "{v}"
    );
    assert!(v["step_peak_mb"].as_f64().unwrap() >= 0.0, "{v}");
    let e = fails(
        &[
            &args[..],
            &seq[..4],
            &["--seq-nonlocal", "3d", "--seq-aggregator", "fc"],
        ]
        .concat(),
    );
    assert!(e.contains("--seq-nonlocal runs before SeqVLAD"), "{e}");
}
