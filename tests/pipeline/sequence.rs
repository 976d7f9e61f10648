//! Sequence-based geo-localization (issue #6): windows over the synthetic city with the
//! tiny random model (always runs), and the corridor (VPR-Bench layout, original ground
//! truth, EfficientNet-Lite0 at 120×160) when `../shared` and the weights are available.

use crate::common;

use common::{tmp, vg};
use std::path::{Path, PathBuf};
use vgloc::aggregate::{AggregatorKind, AggregatorSpec};
use vgloc::dataset::{load_images, ImageRecord, LoadOptions, Role};
use vgloc::index::Metric;
use vgloc::model::zoo::{build_to, Arch, BuildOptions as ModelOptions};
use vgloc::model::ModelCard;
use vgloc::query::build::BuildOptions;
use vgloc::query::extract::ExtractOptions;
use vgloc::query::Pipeline;
use vgloc::sequence::eval::{evaluate_sequences, EvalMode, Reorder, SeqEvalOptions, Truth};
use vgloc::sequence::vprbench::{is_vprbench, VprBench};
use vgloc::sequence::{
    build_sequence_database, build_sequences, describe_sequence, FrameOrder, SeqAggregator,
    SeqDatabase, WindowOptions,
};
use vgloc::synth::{generate, SynthConfig};

fn build(
    model: &Path,
    frames: Vec<ImageRecord>,
    window: &WindowOptions,
    kind: SeqAggregator,
    spec: AggregatorSpec,
) -> SeqDatabase {
    let card = ModelCard::load_for(model).unwrap().unwrap();
    let seqs = build_sequences(frames, window).unwrap();
    let opts = BuildOptions {
        aggregator: spec,
        pca_dim: None,
        metric: Metric::InnerProduct,
        extract: ExtractOptions::default(),
    };
    build_sequence_database(model, card, seqs, kind.into(), window, &opts).unwrap()
}

fn eval_opts(
    mode: EvalMode,
    order: Reorder,
    truth: Truth,
    window: &WindowOptions,
) -> SeqEvalOptions {
    SeqEvalOptions {
        mode,
        order,
        seed: 3,
        truth,
        recall_at: vec![1, 5, 10],
        extract: ExtractOptions::default(),
        window: window.clone(),
        aggregator: None,
        params: Default::default(),
    }
}

/// The synthetic city: streets of places every 10 m, ordered by the place-id field 7
/// (`p0007`, queries `p0007q0`), routes split where frames are more than 40 m apart.
fn city(name: &str) -> (PathBuf, PathBuf, PathBuf) {
    let dir = tmp(name);
    let cfg = SynthConfig {
        seed: 2,
        places: 48,
        height: 72,
        width: 96,
        ..Default::default()
    };
    generate(&cfg, &dir.join("city"), true).unwrap();
    let model = build_to(Arch::Tiny, &ModelOptions::default(), &dir.join("models")).unwrap();
    (dir.clone(), dir.join("city"), model)
}

fn city_window(len: usize) -> WindowOptions {
    WindowOptions {
        len,
        stride: 1,
        order: FrameOrder::Field(7),
        group_field: None,
        max_gap_m: Some(40.0),
    }
}

#[test]
fn synthetic_city_seqvlad_is_order_free_and_cat_is_not() {
    let (dir, city, model) = city("lib");
    let db_frames = load_images(&city, Role::Database, &LoadOptions::default()).unwrap();
    let queries = load_images(&city, Role::Queries, &LoadOptions::default()).unwrap();
    let window = city_window(3);
    // Windows follow the streets: consecutive frames 10 m apart, never across a street.
    let seqs = build_sequences(db_frames.clone(), &window).unwrap();
    assert!(seqs.routes >= 2, "{} routes", seqs.routes);
    for w in &seqs.windows {
        for pair in w.windows(2) {
            let d = seqs.frames[pair[0]].tag.distance(&seqs.frames[pair[1]].tag);
            assert!((d - 10.0).abs() < 0.5, "frames {d} m apart in one window");
        }
    }
    let spec = AggregatorSpec {
        kind: AggregatorKind::Netvlad,
        clusters: 8,
        sample_size: 3000,
        kmeans_iters: 20,
        ..Default::default()
    };
    let run = |sdb: &SeqDatabase, mode, order| {
        let p = Pipeline::open(sdb.db.meta.pipeline.clone(), None).unwrap();
        evaluate_sequences(
            &sdb.db,
            Some(&sdb.seq),
            &p,
            queries.clone(),
            &eval_opts(mode, order, Truth::Radius(25.0), &window),
        )
        .unwrap()
    };
    let vlad = build(
        &model,
        db_frames.clone(),
        &window,
        SeqAggregator::Seqvlad,
        spec.clone(),
    );
    assert_eq!(vlad.db.meta.dim % 8, 0, "K·C with K = 8");
    let normal = run(&vlad, EvalMode::Seq2Seq, Reorder::Normal);
    assert!(normal.report.num_queries > 10);
    assert_eq!(normal.report.queries_without_positives, 0);
    for order in [Reorder::Reverse, Reorder::Shuffle] {
        let other = run(&vlad, EvalMode::Seq2Seq, order);
        assert_eq!(other.predictions, normal.predictions, "{order}");
        assert_eq!(other.report.recall_at, normal.report.recall_at, "{order}");
    }
    // Database rows are recorded by their centre frame and keep their frames.
    let centre = &vlad.db.meta.records[0];
    assert_eq!(vlad.frames_of(0)[1].path, centre.path);
    // CAT: same frames, concatenated in order — reversing the queries changes the ranking.
    let cat = build(
        &model,
        db_frames.clone(),
        &window,
        SeqAggregator::Cat,
        spec.clone(),
    );
    assert_eq!(cat.db.meta.dim, 3 * vlad.db.meta.dim);
    let c_normal = run(&cat, EvalMode::Seq2Seq, Reorder::Normal);
    let c_rev = run(&cat, EvalMode::Seq2Seq, Reorder::Reverse);
    assert_ne!(c_rev.predictions, c_normal.predictions);
    // im2seq: single query images against the SeqVLAD sequences (F=1 is NetVLAD).
    let im = run(&vlad, EvalMode::Im2Seq, Reorder::Normal);
    assert_eq!(
        (im.report.query_frames, im.report.num_queries),
        (1, queries.len())
    );
    // A CAT database cannot take single images; the error says why.
    let p = Pipeline::open(cat.db.meta.pipeline.clone(), None).unwrap();
    let e = evaluate_sequences(
        &cat.db,
        Some(&cat.seq),
        &p,
        queries.clone(),
        &eval_opts(
            EvalMode::Im2Seq,
            Reorder::Normal,
            Truth::Radius(25.0),
            &window,
        ),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("dimensions differ"), "{e}");
    // Saved and loaded with its sidecar; the ranking API returns frames and centre.
    let path = dir.join("seq.vgdb");
    vlad.save(&path).unwrap();
    let back = SeqDatabase::load(&path).unwrap();
    assert_eq!(back.seq, vlad.seq);
    let imgs: Vec<_> = vlad
        .frames_of(2)
        .iter()
        .map(|f| image::open(&f.path).unwrap().to_rgb8())
        .collect();
    let d = describe_sequence(&p_of(&back), SeqAggregator::Seqvlad, None, &imgs).unwrap();
    let ranked = back.rank(&d, 3, &Default::default()).unwrap();
    assert_eq!(ranked[0].row, 2, "a database sequence finds itself");
    assert_eq!(ranked[0].frames.len(), 3);
    std::fs::remove_dir_all(&dir).unwrap();
}

fn p_of(s: &SeqDatabase) -> Pipeline {
    Pipeline::open(s.db.meta.pipeline.clone(), None).unwrap()
}

/// `vgloc index` flags of a small NetVLAD database of `city`: the first 12 make a
/// single-image one, the last 4 order the frames into routes.
fn index_flags(model: &Path, city: &Path) -> Vec<String> {
    let s = |p: &Path| p.to_str().unwrap().to_string();
    [
        "--model",
        &s(model),
        "--database",
        &s(city),
        "--aggregator",
        "netvlad",
        "--clusters",
        "8",
        "--netvlad-sample",
        "3000",
        "--kmeans-iters",
        "20",
        "--seq-order-field",
        "7",
        "--seq-max-gap",
        "40",
    ]
    .map(String::from)
    .to_vec()
}

#[test]
fn cli_builds_and_evaluates_sequences() {
    let (dir, city, model) = city("cli");
    let db = dir.join("seq.vgdb");
    let common = index_flags(&model, &city);
    let index = |extra: &[&str], out: &Path| {
        let mut args: Vec<&str> = vec!["index"];
        args.extend(common.iter().map(String::as_str));
        args.extend(["--out", out.to_str().unwrap()]);
        args.extend(extra);
        vg(&args)
    };
    let (ok, _, err) = index(&["--seq-len", "3", "--seq-stride", "2"], &db);
    assert!(ok, "{err}");
    assert!(
        err.contains("seqvlad sequences") && err.contains("stride 2"),
        "{err}"
    );
    let recall = |extra: &[&str], db: &Path| {
        let json = dir.join("r.json");
        let mut args = vec![
            "eval",
            "--db",
            db.to_str().unwrap(),
            "--queries",
            city.to_str().unwrap(),
            "--seq-order-field",
            "7",
            "--seq-max-gap",
            "40",
            "--json",
            json.to_str().unwrap(),
        ];
        args.extend(extra);
        let (ok, out, err) = vg(&args);
        assert!(ok, "{args:?}: {err}");
        let r: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        (out, r)
    };
    let (table, normal) = recall(&["--mode", "seq2seq"], &db);
    assert!(
        table.contains("seq2seq") && table.contains("R@1"),
        "{table}"
    );
    assert_eq!(normal["query_frames"], 3);
    // The protocol goes with a sequence result as with a single-image one.
    let sha = vgloc::model::zoo::sha256_file(&model).unwrap();
    assert_eq!(normal["protocol"]["model_sha256"], sha.as_str(), "{normal}");
    assert_eq!(normal["protocol"]["fit"]["kind"], "resize", "{normal}");
    assert!(table.contains("protocol: resize to"), "{table}");
    for order in ["reverse", "shuffle"] {
        let (_, r) = recall(&["--mode", "seq2seq", "--order", order], &db);
        assert_eq!(r["recall_at"], normal["recall_at"], "{order}");
    }
    // The mode defaults to seq2seq for a sequence database.
    let (_, dflt) = recall(&[], &db);
    assert_eq!(dflt["recall_at"], normal["recall_at"]);
    let (_, im) = recall(&["--mode", "im2seq"], &db);
    assert_eq!(im["query_frames"], 1);
    // seq2im: query sequences against a single-image NetVLAD database.
    let single = dir.join("single.vgdb");
    let mut args: Vec<&str> = vec!["index"];
    args.extend(common[..12].iter().map(String::as_str));
    args.extend(["--out", single.to_str().unwrap()]);
    let (ok, _, err) = vg(&args);
    assert!(ok, "{err}");
    let (_, si) = recall(&["--mode", "seq2im", "--seq-len", "5"], &single);
    assert_eq!(
        (si["query_frames"].as_u64(), si["database_frames"].as_u64()),
        (Some(5), Some(1))
    );
    // Rewriting the sequence database as a single-image one drops its stale sidecar.
    let side = PathBuf::from(format!("{}.seq.json", db.display()));
    assert!(side.is_file());
    let mut args: Vec<&str> = vec!["index"];
    args.extend(common[..12].iter().map(String::as_str));
    args.extend(["--out", db.to_str().unwrap()]);
    let (ok, _, err) = vg(&args);
    assert!(ok && !side.exists(), "{err}");
    // Errors a user can hit.
    let (ok, _, err) = index(&["--seq-len", "4"], &dir.join("x.vgdb"));
    assert!(!ok && err.contains("odd"), "{err}");
    let (ok, _, err) = index(&["--seq-stride", "2"], &dir.join("x.vgdb"));
    assert!(!ok && err.contains("need --seq-len"), "{err}");
    let (ok, _, err) = vg(&[
        "eval",
        "--db",
        single.to_str().unwrap(),
        "--queries",
        city.to_str().unwrap(),
        "--mode",
        "seq2seq",
    ]);
    assert!(!ok && err.contains("needs a sequence database"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

fn corridor() -> Option<PathBuf> {
    common::shared(
        "data/corridor",
        is_vprbench,
        "is absent or not in the VPR-Bench layout (a fresh clone has no ../shared)",
    )
}

fn lite0() -> Option<PathBuf> {
    common::lite0(tmp("lite0"))
}

/// Corridor, original ground truth, frame windows in file-name order: seq2seq SeqVLAD at
/// F = 3 and 5 beats single-image NetVLAD (F = 1); SeqVLAD is order-free to the bit, CAT
/// is not.
#[test]
fn corridor_seqvlad_beats_single_image_netvlad() {
    let (Some(root), Some(model)) = (corridor(), lite0()) else {
        return;
    };
    let data = VprBench::load(&root).unwrap();
    let truth = Truth::Lists(data.by_name());
    let spec = AggregatorSpec {
        kind: AggregatorKind::Netvlad,
        ..Default::default()
    };
    let window = |len| WindowOptions {
        len,
        ..Default::default()
    };
    let run = |sdb: &SeqDatabase, f: usize, order| {
        evaluate_sequences(
            &sdb.db,
            Some(&sdb.seq),
            &p_of(sdb),
            data.queries.clone(),
            &eval_opts(EvalMode::Seq2Seq, order, truth.clone(), &window(f)),
        )
        .unwrap()
    };
    let mut r1 = Vec::new();
    for f in [1, 3, 5] {
        let sdb = build(
            &model,
            data.refs.clone(),
            &window(f),
            SeqAggregator::Seqvlad,
            spec.clone(),
        );
        let normal = run(&sdb, f, Reorder::Normal);
        assert_eq!(normal.report.num_queries, 111 - (f - 1));
        if f > 1 {
            for order in [Reorder::Reverse, Reorder::Shuffle] {
                let other = run(&sdb, f, order);
                assert_eq!(other.predictions, normal.predictions, "F={f} {order}");
                assert_eq!(
                    other.report.recall_at, normal.report.recall_at,
                    "F={f} {order}"
                );
            }
        }
        r1.push(normal.report.recall_at["1"]);
    }
    eprintln!("corridor seq2seq seqvlad R@1 at F=1,3,5: {r1:?}");
    // F = 1 is single-image NetVLAD-64 seed 0 with α·ĉ (reference 84.7–89.2 over seeds;
    // ours 88.3).
    assert!((86.5..=92.0).contains(&r1[0]), "F=1 R@1 {}", r1[0]);
    assert!(r1[1] > r1[0] && r1[2] > r1[0], "{r1:?}");
    // CAT at F = 3: reversing the query frames changes Recall@1.
    let cat = build(
        &model,
        data.refs.clone(),
        &window(3),
        SeqAggregator::Cat,
        spec,
    );
    let (n, rev) = (
        run(&cat, 3, Reorder::Normal),
        run(&cat, 3, Reorder::Reverse),
    );
    eprintln!(
        "corridor CAT F=3 R@1 normal {} reverse {}",
        n.report.recall_at["1"], rev.report.recall_at["1"]
    );
    assert_ne!(n.report.recall_at["1"], rev.report.recall_at["1"]);
}
