//! Transformer backbones end to end (issue #24): small ViT, CCT and TimeSformer variants (32×32,
//! 2 blocks, width 32) built with `vgloc models build`, indexed with `vgloc index
//! --seq-len 3`, evaluated with `vgloc eval` (seq2seq) and served on `POST /localize-seq`,
//! over a small synthetic city; a frame count the whole-clip model does not take is a clear
//! error on the command line and a 400 on the server.

use crate::common;

use common::http::*;
use common::server::{start, test_config_for};
use common::spec::conforms;
use common::{fails, ok, s, synth, tmp, vg};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use vgloc::sequence::SeqDatabase;

/// The small-variant flags of every transformer here.
const SMALL: [&str; 8] = [
    "--size", "32", "--blocks", "2", "--width", "32", "--heads", "2",
];

/// Windows: frames ordered by name field 7, routes split at gaps over 40 m.
const WINDOW: [&str; 4] = ["--seq-order-field", "7", "--seq-max-gap", "40"];

struct Fixture {
    dir: PathBuf,
    city: PathBuf,
    /// (arch, database, what `index` printed).
    dbs: Vec<(&'static str, PathBuf, String)>,
}

/// Builds the three models and their sequence databases from the command line, once.
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tmp("transformer-seq");
        let city = dir.join("city");
        synth(&city, "24", ["48", "64"], "2");
        let models = dir.join("models");
        let cases: [(&str, &[&str]); 3] = [
            (
                "vit-b16",
                &[
                    "--aggregator",
                    "netvlad",
                    "--clusters",
                    "4",
                    "--netvlad-sample",
                    "600",
                    "--kmeans-iters",
                    "10",
                    "--seq-aggregator",
                    "seqvlad",
                ],
            ),
            (
                "cct-14-7x2",
                &["--aggregator", "gem", "--seq-aggregator", "cat"],
            ),
            // A whole-clip model: the aggregator defaults to clip, none is needed.
            ("timesformer-b16", &[]),
        ];
        let mut dbs = Vec::new();
        for (arch, extra) in cases {
            let mut args = vec!["models", "build", arch, "--out", s(&models), "--seed", "3"];
            args.extend(SMALL);
            let out = ok(&args);
            assert!(out.contains("params:") && out.contains("FLOPs"), "{out}");
            let db = dir.join(format!("{arch}.vgdb"));
            let model = models.join(format!("{arch}.onnx"));
            let mut args = vec!["index", "--model", s(&model), "--database", s(&city)];
            args.extend(["--out", s(&db), "--seq-len", "3"]);
            args.extend(WINDOW);
            args.extend(extra);
            let (good, _, err) = vg(&args);
            assert!(good, "index {arch}: {err}");
            dbs.push((arch, db, err));
        }
        Fixture { dir, city, dbs }
    })
}

fn db_of(arch: &str) -> &'static Path {
    let f = fixture();
    &f.dbs.iter().find(|(a, ..)| *a == arch).unwrap().1
}

/// Frame counts and aggregators a whole-clip model does not take, and transformer flags on a
/// CNN: each refused with what to do.
fn whole_clip_misuse_is_named(f: &Fixture, models: &Path) {
    let ts = models.join("timesformer-b16.onnx");
    let index = |extra: &[&str]| {
        let out = f.dir.join("bad.vgdb");
        let mut args = vec![
            "index",
            "--model",
            s(&ts),
            "--database",
            s(&f.city),
            "--out",
            s(&out),
        ];
        args.extend(WINDOW);
        args.extend(extra);
        fails(&args)
    };
    let e = index(&["--seq-len", "5"]);
    assert!(
        e.contains("exactly 3 frames") && e.contains("--seq-len 3"),
        "{e}"
    );
    let out = f.dir.join("bad.vgdb");
    let single = [
        "index",
        "--model",
        s(&ts),
        "--database",
        s(&f.city),
        "--out",
        s(&out),
    ];
    let e = fails(&[&single[..], &["--aggregator", "gem"]].concat());
    assert!(e.contains("not single images"), "{e}");
    let e = index(&[
        "--seq-len",
        "3",
        "--seq-aggregator",
        "mean",
        "--aggregator",
        "gem",
    ]);
    assert!(e.contains("use --seq-aggregator clip"), "{e}");
    let mut args = vec![
        "eval",
        "--db",
        s(db_of("timesformer-b16")),
        "--queries",
        s(&f.city),
    ];
    args.extend(WINDOW);
    let mut five = args.clone();
    five.extend(["--seq-len", "5"]);
    let e = fails(&five);
    assert!(
        e.contains("exactly 3 frames") && e.contains("have 5"),
        "{e}"
    );
    args.extend(["--mode", "im2seq"]);
    let e = fails(&args);
    assert!(
        e.contains("exactly 3 frames") && e.contains("have 1"),
        "{e}"
    );
    let vit = models.join("vit-b16.onnx");
    let mut args = vec![
        "index",
        "--model",
        s(&vit),
        "--database",
        s(&f.city),
        "--out",
        s(&out),
    ];
    args.extend(["--seq-len", "3", "--seq-aggregator", "clip"]);
    let e = fails(&args);
    assert!(e.contains("needs a clip model"), "{e}");
    let e = fails(&[
        "models",
        "build",
        "resnet18-conv4",
        "--blocks",
        "2",
        "--out",
        s(&out),
    ]);
    assert!(e.contains("transformer backbones"), "{e}");
}

/// A user's checkpoint (timm names; the fixture of tests/models/transformer_runtime.rs)
/// from the CLI, and one of the wrong width refused naming the tensor.
fn user_checkpoints_load(f: &Fixture) {
    let weights =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/transformers/vit-b16.pth");
    let loaded = f.dir.join("loaded");
    let mut args = vec![
        "models",
        "build",
        "vit-b16",
        "--weights",
        s(&weights),
        "--out",
        s(&loaded),
    ];
    args.extend(SMALL);
    ok(&args);
    let card = std::fs::read_to_string(loaded.join("vit-b16.json")).unwrap();
    assert!(card.contains("PyTorch checkpoint"), "{card}");
    let e = fails(&[
        "models",
        "build",
        "vit-b16",
        "--weights",
        s(&weights),
        "--out",
        s(&loaded),
    ]);
    assert!(
        e.contains("patch_embed.proj.weight") && e.contains("[768, 3, 16, 16]"),
        "{e}"
    );
}

#[test]
fn transformers_build_index_and_evaluate_from_the_cli() {
    let f = fixture();
    let models = f.dir.join("models");
    // The sidecars say what each model is.
    let card = |arch: &str| -> serde_json::Value {
        let p = models.join(format!("{arch}.json"));
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    assert_eq!(card("timesformer-b16")["clip"]["output"], "descriptor");
    assert_eq!(card("timesformer-b16")["clip"]["frames"], 3);
    assert_eq!(card("vit-b16")["clip"]["output"], "tokens");
    assert_eq!(card("vit-b16")["clip"]["tokens"], 4);
    let info = ok(&["models", "info", s(&models.join("timesformer-b16.onnx"))]);
    assert!(
        info.contains("1×3×3×32×32") && info.contains("output:     1×32"),
        "{info}"
    );
    // (arch, sequence aggregator, descriptor dimension).
    for (arch, kind, dim) in [
        ("vit-b16", "seqvlad", 4 * 32),
        ("cct-14-7x2", "cat", 3 * 32),
        ("timesformer-b16", "clip", 32),
    ] {
        let (_, db, printed) = f.dbs.iter().find(|(a, ..)| *a == arch).unwrap();
        assert!(printed.contains(&format!("{kind} sequences")), "{printed}");
        let json = f.dir.join(format!("{arch}.json"));
        let mut args = vec!["eval", "--db", s(db), "--queries", s(&f.city)];
        args.extend(WINDOW);
        args.extend(["--json", s(&json)]);
        ok(&args);
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(r["seq_aggregator"], kind, "{r}");
        assert_eq!(
            (r["query_frames"].as_u64(), r["descriptor_dim"].as_u64()),
            (Some(3), Some(dim)),
            "{r}"
        );
        assert!(r["num_queries"].as_u64().unwrap() > 5, "{r}");
        let r1 = r["recall_at"]["1"].as_f64().unwrap();
        let r10 = r["recall_at"]["10"].as_f64().unwrap();
        assert!((0.0..=r10).contains(&r1) && r10 <= 100.0, "{r}");
    }
    whole_clip_misuse_is_named(f, &models);
    user_checkpoints_load(f);
}

fn server(arch: &str) -> SocketAddr {
    static S: OnceLock<Vec<(String, SocketAddr)>> = OnceLock::new();
    let all = S.get_or_init(|| {
        ["vit-b16", "timesformer-b16"]
            .iter()
            .map(|a| (a.to_string(), start(test_config_for(db_of(a)))))
            .collect()
    });
    all.iter().find(|(a, _)| a == arch).unwrap().1
}

fn post_frames(addr: SocketAddr, frames: &[&vgloc::dataset::ImageRecord]) -> Reply {
    let bytes: Vec<Vec<u8>> = frames.iter().map(|r| read(&r.path)).collect();
    let fields: Vec<(&str, &[u8])> = bytes.iter().map(|b| ("frame", b.as_slice())).collect();
    let (ct, body) = multipart(&fields);
    post(addr, "/localize-seq?k=3", Some(&ct), &body)
}

#[test]
fn transformer_sequence_databases_answer_localize_seq() {
    for arch in ["timesformer-b16", "vit-b16"] {
        let sdb = SeqDatabase::load(db_of(arch)).unwrap();
        let addr = server(arch);
        let n = sdb.db.len();
        for i in [0, n / 2, n - 1] {
            let r = post_frames(addr, &sdb.frames_of(i));
            assert_eq!(r.status, 200, "{arch}: {}", r.text());
            conforms("post", Some("/localize-seq"), &r);
            let top = &r.json()["candidates"][0];
            assert_eq!(top["id"].as_u64(), Some(i as u64), "{arch}: {top}");
            assert!(top["score"].as_f64().unwrap() > 0.999, "{arch}: {top}");
        }
        let v = get(addr, "/v1/info");
        conforms("get", Some("/v1/info"), &v);
        let two = &sdb.frames_of(1)[..2];
        let r = post_frames(addr, two);
        if arch == "timesformer-b16" {
            assert_eq!(v.json()["sequence"]["aggregator"], "clip");
            assert_eq!(v.json()["sequence"]["query_frames"], "exactly 3");
            assert_eq!(
                (r.status, r.code()),
                (400, "wrong_frame_count".into()),
                "{}",
                r.text()
            );
            assert!(
                r.text().contains("exactly 3 frames") && r.text().contains("got 2"),
                "{}",
                r.text()
            );
            conforms("post", Some("/localize-seq"), &r);
            // A single image cannot be matched against clips of 3 frames.
            let img = read(&sdb.frames_of(0)[1].path);
            let (ct, body) = multipart(&[("image", img.as_slice())]);
            let r = post(addr, "/localize", Some(&ct), &body);
            assert_eq!(
                (r.status, r.code()),
                (409, "needs_sequence".into()),
                "{}",
                r.text()
            );
            assert!(r.text().contains("clip sequence database"), "{}", r.text());
        } else {
            // SeqVLAD over the tokens of any number of frames.
            assert_eq!(r.status, 200, "{}", r.text());
        }
    }
}
