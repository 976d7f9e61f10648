//! `vgloc train --seq-len F` (thesis chapter 6): each trainable sequence aggregator trained on
//! the tiny city's sequences, then `index --head` → `eval` seq2seq → `/localize-seq`, and the
//! flags that cannot work refused before anything is written.

use crate::common;

use common::{fails, ok, s, tiny_training_setup, tmp, train_args, TRAIN_SMALL};

/// `TRAIN_SMALL` with one negative: the tiny city's 3-frame sequences overlap their
/// neighbours, so few database sequences are farther than the soft-positive radius.
fn small() -> Vec<&'static str> {
    let mut v = TRAIN_SMALL.to_vec();
    let i = v.iter().position(|a| *a == "--negs-num-per-query").unwrap();
    v[i + 1] = "1";
    v
}
use std::path::Path;
use vgloc::sequence::SeqDatabase;

const SEQ: [&str; 6] = [
    "--seq-len",
    "3",
    "--seq-order-field",
    "7",
    "--seq-max-gap",
    "40",
];

fn train(model: &Path, city: &Path, head: &Path, extra: &[&str]) -> String {
    let base = train_args(model, city, head);
    ok(&[&base[..], &small(), &SEQ[..], extra].concat())
}

fn head_json(head: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(head).unwrap()).unwrap()
}

#[test]
fn each_sequence_aggregator_trains_indexes_evaluates_and_serves() {
    let root = tmp("seq");
    let (city, model) = tiny_training_setup(&root, "train,val,test");
    let runs: [(&str, &[&str]); 4] = [
        ("seqvlad", &["--aggregator", "netvlad"]),
        (
            "nonlocal",
            &[
                "--aggregator",
                "netvlad",
                "--seq-nonlocal",
                "2d+t",
                "--seq-nl-channels",
                "8",
            ],
        ),
        ("fc", &["--aggregator", "gem", "--seq-aggregator", "fc"]),
        (
            "transformer",
            &[
                "--aggregator",
                "gem",
                "--seq-aggregator",
                "transformer",
                "--seq-heads",
                "4",
                "--seq-blocks",
                "2",
                "--seq-init",
                "random",
            ],
        ),
    ];
    for (name, flags) in runs {
        let kind = if name == "nonlocal" { "seqvlad" } else { name };
        let head = root.join(format!("{name}.head.json"));
        let out = train(&model, &city, &head, flags);
        assert!(out.contains("test split ("), "{name}: {out}");
        let h = head_json(&head);
        assert_eq!(h["sequence"]["aggregator"], kind, "{name}");
        assert_eq!(h["sequence"]["frames"], 3, "{name}");
        assert_eq!(h["sequence"]["layer"].is_object(), name != "seqvlad");
        if name == "fc" {
            // Weights are written packed (base64 of their float32 bytes), not as numbers.
            let w = &h["sequence"]["layer"]["linear"]["weight"];
            assert!(w.as_str().unwrap().starts_with("f32le:"), "{w}");
        }
        let log =
            std::fs::read_to_string(root.join(format!("{name}.head.json.log.jsonl"))).unwrap();
        let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
        assert!(first["loss"].as_f64().unwrap().is_finite(), "{name}: {log}");
        // The head's sequence aggregator and layer go into the sequence database.
        let db = root.join(format!("{name}.vgdb"));
        let built = ok(&[
            &["index", "--model", s(&model), "--head", s(&head)][..],
            &["--database", s(&city), "--out", s(&db)],
            &SEQ,
        ]
        .concat());
        assert!(built.is_empty() || !built.contains("error"));
        let sdb = SeqDatabase::load(&db).unwrap();
        assert_eq!(sdb.seq.aggregator.as_str(), kind);
        assert_eq!(sdb.seq.layer.is_some(), name != "seqvlad");
        let eval = ok(&[&["eval", "--db", s(&db), "--queries", s(&city)][..], &SEQ].concat());
        assert!(eval.contains("seq2seq") && eval.contains("R@1"), "{eval}");
        if name == "nonlocal" {
            // Named with its parameters in the report; order-free and of any F, as SeqVLAD.
            assert!(
                eval.contains(
                    "seqvlad + non-local 2d+t (64→8 channels, residual weight 1), 4272 parameters"
                ),
                "{eval}"
            );
            let rev = ok(&[
                &["eval", "--db", s(&db), "--queries", s(&city)][..],
                &SEQ,
                &["--order", "reverse"],
            ]
            .concat());
            let r1 = |t: &str| t.lines().find(|l| l.contains("R@1")).unwrap().to_string();
            assert_eq!(r1(&eval), r1(&rev), "reversed queries rank differently");
            nonlocal_serves(&db);
        }
        if name == "fc" || name == "transformer" {
            // Laid out per frame position: another F is refused, naming both.
            let e = fails(
                &[
                    &["eval", "--db", s(&db), "--queries", s(&city)][..],
                    &SEQ[2..],
                    &["--seq-len", "5"],
                ]
                .concat(),
            );
            assert!(
                e.contains("5 query frames") && e.contains("3 database frames"),
                "{e}"
            );
            serve_checks(&db, name);
        }
    }
}

/// `/localize-seq` on a trained-layer database: F frames rank; another count is a 400 that
/// says why; `/v1/info` names the layer.
fn serve_checks(db: &Path, name: &str) {
    use common::http::*;
    use common::server::*;
    use common::spec::conforms;
    let addr = start(test_config_for(db));
    let reply = get(addr, "/v1/info");
    // openapi.yaml's `sequence` object is closed: `layer` must be declared there.
    conforms("get", Some("/v1/info"), &reply);
    let info = reply.json();
    assert_eq!(info["sequence"]["aggregator"], name, "{info}");
    assert!(info["sequence"]["layer"]
        .as_str()
        .unwrap()
        .starts_with(name));
    assert_eq!(info["sequence"]["query_frames"], "exactly 3");
    let sdb = SeqDatabase::load(db).unwrap();
    let frames: Vec<Vec<u8>> = sdb.frames_of(1).iter().map(|f| read(&f.path)).collect();
    let parts: Vec<(&str, &[u8])> = frames.iter().map(|b| ("frame", b.as_slice())).collect();
    let (ct, body) = multipart(&parts);
    let r = post(addr, "/localize-seq", Some(&ct), &body);
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("post", Some("/localize-seq"), &r);
    assert!(!r.json()["candidates"].as_array().unwrap().is_empty());
    let (ct, body) = multipart(&parts[..2]);
    let r = post(addr, "/localize-seq", Some(&ct), &body);
    assert_eq!(r.status, 400, "{}", r.text());
    assert_eq!(r.code(), "wrong_frame_count");
    conforms("post", Some("/localize-seq"), &r);
    assert!(
        r.text().contains("trained layer takes F frames"),
        "{}",
        r.text()
    );
}

/// `/localize-seq` with non-local blocks: any frame count, the same candidates for the
/// frames in either order, the blocks named in `/v1/info`.
fn nonlocal_serves(db: &Path) {
    use common::http::*;
    use common::server::*;
    use common::spec::conforms;
    let addr = start(test_config_for(db));
    let reply = get(addr, "/v1/info");
    conforms("get", Some("/v1/info"), &reply);
    let info = reply.json();
    assert_eq!(info["sequence"]["aggregator"], "seqvlad", "{info}");
    assert!(
        (info["sequence"]["layer"].as_str().unwrap()).starts_with("non-local 2d+t"),
        "{info}"
    );
    assert_eq!(info["sequence"]["query_frames"], "1 or more");
    let sdb = SeqDatabase::load(db).unwrap();
    let frames: Vec<Vec<u8>> = sdb.frames_of(1).iter().map(|f| read(&f.path)).collect();
    let ask = |order: &[usize]| {
        let parts: Vec<(&str, &[u8])> = (order.iter())
            .map(|&i| ("frame", frames[i].as_slice()))
            .collect();
        let (ct, body) = multipart(&parts);
        let r = post(addr, "/localize-seq", Some(&ct), &body);
        assert_eq!(r.status, 200, "{}", r.text());
        conforms("post", Some("/localize-seq"), &r);
        let c = r.json()["candidates"].clone();
        assert!(!c.as_array().unwrap().is_empty());
        c.as_array()
            .unwrap()
            .iter()
            .map(|x| (x["id"].clone(), x["score"].clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(
        ask(&[0, 1, 2]),
        ask(&[2, 1, 0]),
        "frame order changed the ranking"
    );
    ask(&[0, 1]);
}

/// Sequence training flags that cannot work, and a phrase of the error that says why.
const REFUSED_FLAGS: [(&[&str], &str); 5] = [
    (&["--aggregator", "gem"], "use --aggregator netvlad"),
    (
        &[
            "--aggregator",
            "gem",
            "--seq-aggregator",
            "fc",
            "--seq-nonlocal",
            "3d",
        ],
        "--seq-nonlocal runs before SeqVLAD",
    ),
    (
        &[
            "--aggregator",
            "netvlad",
            "--seq-nonlocal",
            "2d",
            "--seq-nl-channels",
            "500",
        ],
        "bottleneck must have 1 to 64 channels (the map's), got 500",
    ),
    (
        &["--aggregator", "netvlad", "--augment", "hflip=0.5"],
        "--augment is not available with --seq-len",
    ),
    (
        &[
            "--aggregator",
            "gem",
            "--seq-aggregator",
            "transformer",
            "--seq-heads",
            "5",
        ],
        "5 attention heads do not divide",
    ),
];

#[test]
fn impossible_sequence_training_is_refused_before_anything_is_written() {
    let root = tmp("seq-bad");
    let (city, model) = tiny_training_setup(&root, "train,val");
    let head = root.join("bad.head.json");
    let base = train_args(&model, &city, &head);
    for (flags, want) in REFUSED_FLAGS {
        let e = fails(&[&base[..], &small(), &SEQ[..], flags].concat());
        assert!(e.contains(want), "{flags:?}: {e}");
        assert!(!head.exists(), "{flags:?} wrote a head");
    }
    let nv = ["--aggregator", "netvlad"];
    let e = fails(&[&base[..], &small(), &nv, &SEQ[2..], &["--seq-len", "4"]].concat());
    assert!(e.contains("must be odd"), "{e}");
    let e = fails(
        &[
            &base[..],
            &small(),
            &nv,
            &SEQ[..4],
            &["--seq-max-gap", "0.5"],
        ]
        .concat(),
    );
    assert!(
        e.contains("train database frames") && e.contains("no sequence of 3 frames"),
        "{e}"
    );
    assert!(!head.exists());
    // Sequence flags without --seq-len, and a trained layer the database cannot take.
    let e = fails(
        &[
            &base[..],
            &["--aggregator", "gem", "--seq-aggregator", "fc"],
        ]
        .concat(),
    );
    assert!(e.contains("need --seq-len F"), "{e}");
    let e = fails(
        &[
            &["index", "--model", s(&model), "--aggregator", "gem"][..],
            &["--database", s(&city), "--out", s(&root.join("x.vgdb"))],
            &SEQ,
            &["--seq-aggregator", "fc"],
        ]
        .concat(),
    );
    assert!(e.contains("is a trained layer"), "{e}");
    // --resume refuses a state trained on other units.
    train(
        &model,
        &city,
        &head,
        &["--aggregator", "netvlad", "--no-test"],
    );
    let single = [
        &base[..],
        &small(),
        &["--aggregator", "netvlad", "--resume"],
    ]
    .concat();
    let e = fails(&single);
    assert!(
        e.contains("on 3-frame seqvlad sequences, not on single images"),
        "{e}"
    );
}
