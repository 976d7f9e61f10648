//! `vgloc train`: mining on a hand-made example, the loop on a small set of real feature-map
//! shapes (loss decreases, a seed repeats), heads imported from DVGB checkpoints against the
//! checkpoint's own formula, and the CLI end to end on a tiny synthetic city with the `tiny`
//! ONNX backbone: train, resume, `index --head`, `eval`, and the errors.

use crate::common;

use common::{fails, ok, s, synth, tiny_training_setup, tmp, train_args, vg, TRAIN_SMALL};
use std::path::Path;
use vgloc::aggregate::{
    Aggregator, AggregatorKind, AggregatorSpec, BoqShape, Gem, L2Mode, MixVprShape,
};
use vgloc::dataset::{GeoTag, ImageRecord};
use vgloc::model::pth::load_pth;
use vgloc::model::FeatureMap;
use vgloc::rng::Rng;
use vgloc::train::cache::MapCache;
use vgloc::train::import::head_from_state_dict;
use vgloc::train::mining::{mine, Described, Mining, MiningOptions, MiningSet};
use vgloc::train::optim::OptimKind;
use vgloc::train::pairs::MultiSimilarity;
use vgloc::train::run::{train, LoopOptions, LossKind, SplitMaps, TrainState};
use vgloc::train::{initial_head, FcInit};
use vgloc::trainable::Layer;

fn rec(east: f64) -> ImageRecord {
    let name = format!("@{east}@0@.jpg");
    ImageRecord {
        path: name.clone().into(),
        tag: GeoTag::parse_file_name(&name).unwrap(),
    }
}

// ---------------------------------------------------------------- mining

/// Database along a line; the query at 0 m has hard positives db0 (0 m), db1 (5 m) and a
/// soft positive db2 (20 m), which is its nearest descriptor and must never be a negative.
fn hand_made() -> (MiningSet, Vec<f32>, Vec<f32>) {
    let east = [0.0, 5.0, 20.0, 40.0, 60.0, 80.0, 100.0];
    let db: Vec<_> = east.iter().map(|&e| rec(e)).collect();
    let queries = [rec(0.0), rec(101.0)];
    let set = MiningSet::new(&db, &queries, 10.0, 25.0).unwrap();
    let angle = |t: f32| [t.cos(), t.sin()];
    let db_desc: Vec<f32> = [0.5, 0.1, 0.05, 0.2, 0.3, 1.0, 2.0]
        .iter()
        .flat_map(|&t| angle(t))
        .collect();
    let q_desc: Vec<f32> = [0.0, 2.0].iter().flat_map(|&t| angle(t)).collect();
    (set, db_desc, q_desc)
}

fn opts(method: Mining, neg_samples_num: usize) -> MiningOptions {
    MiningOptions {
        method,
        neg_samples_num,
        negs_num_per_query: 2,
        cache_refresh_rate: 10,
    }
}

fn mined(
    set: &MiningSet,
    o: &MiningOptions,
    seed: u64,
    cache: &mut [Vec<usize>],
    db_desc: &[f32],
    q_desc: &[f32],
) -> anyhow::Result<Vec<vgloc::train::mining::Triplet>> {
    let mut describe = |db: &[usize], q: &[usize]| -> anyhow::Result<Described> {
        Ok(Described {
            dim: 2,
            database: db
                .iter()
                .flat_map(|&i| db_desc[2 * i..2 * i + 2].to_vec())
                .collect(),
            queries: q
                .iter()
                .flat_map(|&i| q_desc[2 * i..2 * i + 2].to_vec())
                .collect(),
        })
    };
    mine(set, o, &mut Rng::new(seed), cache, &mut describe)
}

#[test]
fn mining_never_picks_a_soft_positive_and_finds_the_nearest_negatives() {
    let (set, db, q) = hand_made();
    assert_eq!((set.len(), set.dropped), (2, 0));
    assert_eq!(set.hard[0], vec![0, 1]);
    assert_eq!(set.soft[0], vec![0, 1, 2]);
    let by_query = |t: Vec<vgloc::train::mining::Triplet>| {
        let mut t = t;
        t.sort_by_key(|x| x.query);
        t
    };
    for method in [Mining::Partial, Mining::Full] {
        let mut cache = vec![Vec::new(); 2];
        let t = by_query(mined(&set, &opts(method, 1000), 1, &mut cache, &db, &q).unwrap());
        // Best positive: db1 (0.1 rad) is nearer than db0 (0.5 rad); db2 (0.05) is soft.
        assert_eq!(
            (t[0].positive, &t[0].negatives),
            (1, &vec![3, 4]),
            "{method:?}"
        );
        // The far query (101 m, 2 rad): hard db6; soft db6 and db5 (21 m away); nearest db0, db4.
        assert_eq!(
            (t[1].positive, &t[1].negatives),
            (6, &vec![0, 4]),
            "{method:?}"
        );
        if method == Mining::Full {
            assert_eq!(cache[0], vec![3, 4]);
            // One fresh random image per query, plus last loop's negatives: still 3 and 4.
            for seed in 0..10 {
                let t = by_query(mined(&set, &opts(method, 1), seed, &mut cache, &db, &q).unwrap());
                assert_eq!(t[0].negatives, vec![3, 4]);
            }
        }
    }
    // Partial with one sampled image: too few negatives is an error that says why.
    let e = mined(
        &set,
        &opts(Mining::Partial, 1),
        3,
        &mut [vec![], vec![]],
        &db,
        &q,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("fewer than --negs-num-per-query 2"), "{e}");
    for seed in 0..50 {
        let t = by_query(
            mined(
                &set,
                &opts(Mining::Random, 1000),
                seed,
                &mut [vec![], vec![]],
                &db,
                &q,
            )
            .unwrap(),
        );
        for (tr, soft) in t.iter().zip(&set.soft) {
            assert_eq!(tr.negatives.len(), 2);
            assert!(tr.negatives.iter().all(|n| !soft.contains(n)), "{tr:?}");
            assert_ne!(tr.negatives[0], tr.negatives[1]);
        }
    }
}

#[test]
fn queries_without_a_hard_positive_are_dropped_and_none_left_is_an_error() {
    let db = [rec(0.0), rec(50.0)];
    let set = MiningSet::new(&db, &[rec(1.0), rec(30.0)], 10.0, 25.0).unwrap();
    assert_eq!(
        (set.len(), set.dropped, set.query_ids.clone()),
        (1, 1, vec![0])
    );
    let e = MiningSet::new(&db, &[rec(30.0)], 10.0, 25.0)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("no training query has a database image within 10 m"),
        "{e}"
    );
}

// ---------------------------------------------------------------- the loop

fn random_map(c: usize, seed: u64, base: Option<&FeatureMap>, noise: f32) -> FeatureMap {
    let mut rng = Rng::new(seed);
    let n = c * 9;
    let data = (0..n)
        .map(|i| base.map_or(0.0, |b| b.data[i]) + noise * rng.range_f32(-1.0, 1.0))
        .collect();
    FeatureMap::new(c, 3, 3, data).unwrap()
}

/// Places 30 m apart; each query is its place's map plus strong noise.
fn split(places: usize, seed: u64) -> SplitMaps {
    let (mut database, mut queries) = (MapCache::default(), MapCache::default());
    let (mut dbr, mut qr) = (Vec::new(), Vec::new());
    for p in 0..places {
        let m = random_map(8, seed * 1000 + p as u64, None, 1.0);
        database.push(&m).unwrap();
        queries
            .push(&random_map(8, seed * 1000 + 500 + p as u64, Some(&m), 0.9))
            .unwrap();
        dbr.push(rec(30.0 * p as f64));
        qr.push(rec(30.0 * p as f64 + 3.0));
    }
    SplitMaps::images(dbr, database, qr, queries, 25.0)
}

fn loop_opts(seed: u64) -> LoopOptions {
    LoopOptions {
        mining: MiningOptions {
            method: Mining::Partial,
            neg_samples_num: 1000,
            negs_num_per_query: 3,
            cache_refresh_rate: 24,
        },
        train_batch_size: 4,
        margin: 0.1,
        optim: OptimKind::Adam,
        lr: 1e-2,
        backbone_lr: 1e-5,
        seq_lr: None,
        epochs_num: 4,
        patience: 10,
        queries_per_epoch: 48,
        val_positive_dist: 25.0,
        seed,
        progress: false,
        loss: LossKind::Triplet,
        ms: MultiSimilarity::default(),
        images_per_place: 4,
    }
}

fn run_loop(kind: AggregatorKind, fc: Option<usize>, seed: u64) -> TrainState {
    run_loop_with(kind, fc, loop_opts_for(kind, seed))
}

/// [`loop_opts`] at a rate the head trains at: attention (BoQ) diverges at 1e-2 with Adam,
/// as transformers do.
fn loop_opts_for(kind: AggregatorKind, seed: u64) -> LoopOptions {
    let lr = match kind {
        AggregatorKind::Boq => 1e-3,
        _ => 1e-2,
    };
    LoopOptions {
        lr,
        ..loop_opts(seed)
    }
}

fn run_loop_with(kind: AggregatorKind, fc: Option<usize>, o: LoopOptions) -> TrainState {
    let (tr, val) = (split(24, 1), split(12, 2));
    let set = MiningSet::new(&tr.db_records, &tr.q_records, 10.0, 25.0).unwrap();
    // Small sizes: MixVPR at its 1024 × 4 default ranks these maps without a violated
    // triplet from the start (no loss to lower).
    let spec = AggregatorSpec {
        kind,
        clusters: 4,
        sample_size: 200,
        out_channels: Some(8),
        mixvpr: MixVprShape {
            out_rows: 1,
            depth: 1,
            ..MixVprShape::default()
        },
        boq: BoqShape {
            proj_channels: 64,
            queries: 4,
            layers: 2,
            rows: 2,
        },
        ..Default::default()
    };
    let head = initial_head(&spec, fc, FcInit::Identity, &tr.database).unwrap();
    let state = TrainState::new(head, None, None, set.len(), &val, &o).unwrap();
    train(None, &tr, &set, &val, &o, state, None, &mut |_| Ok(())).unwrap()
}

#[test]
fn loss_decreases_and_a_seed_gives_identical_weights() {
    // Every head with parameters; GeM with its FC layer.
    for &kind in AggregatorKind::TRAINABLE {
        let fc = (kind == AggregatorKind::Gem).then_some(6);
        let a = run_loop(kind, fc, 7);
        let losses: Vec<f64> = a.history.iter().map(|l| l.loss).collect();
        assert_eq!(losses.len(), 4);
        assert!(losses[3] < 0.8 * losses[0], "{kind:?}: loss {losses:?}");
        let b = run_loop(kind, fc, 7);
        assert_eq!(
            a.head.flat_params(),
            b.head.flat_params(),
            "{kind:?}: same seed, other weights"
        );
        assert_eq!(a.history.len(), b.history.len());
        let c = run_loop(kind, fc, 8);
        assert_ne!(
            a.head.flat_params(),
            c.head.flat_params(),
            "{kind:?}: the seed changes nothing"
        );
    }
}

#[test]
fn the_multi_similarity_loss_over_place_batches_trains_every_head() {
    // 4 places × K (each query here has one hard positive: places of 2 images).
    for &kind in AggregatorKind::TRAINABLE {
        let fc = (kind == AggregatorKind::Gem).then_some(6);
        let o = LoopOptions {
            loss: LossKind::MultiSimilarity,
            ..loop_opts_for(kind, 7)
        };
        let s = run_loop_with(kind, fc, o);
        let losses: Vec<f64> = s.history.iter().map(|l| l.loss).collect();
        assert!(losses[3] < losses[0], "{kind:?}: loss {losses:?}");
        assert!(s.history.iter().all(|l| l.pairs > 0 && l.triplets == 0));
    }
    let bad = LoopOptions {
        loss: LossKind::MultiSimilarity,
        images_per_place: 1,
        ..loop_opts(7)
    };
    let e = bad.check().unwrap_err().to_string();
    assert!(e.contains("--images-per-place"), "{e}");
}

#[test]
fn training_never_returns_a_head_that_validates_worse_than_its_start() {
    // One epoch at a learning rate that makes this head validate worse than its k-means
    // start (seed 3: R@1 drops, R@5 ties): the start must come back. DVGB starts its best
    // R@5 at 0, so it would keep the worse epoch.
    let opts = |epochs: usize| LoopOptions {
        lr: 5.0,
        epochs_num: epochs,
        ..loop_opts(3)
    };
    let s = run_loop_with(AggregatorKind::Netvlad, None, opts(1));
    let epoch = &s.history[0];
    assert!(
        (epoch.val_r5, epoch.val_r1) < (s.initial.1, s.initial.0),
        "the epoch did not validate worse than the start: {epoch:?} vs {:?}",
        s.initial
    );
    assert!(!epoch.best);
    let start = run_loop_with(AggregatorKind::Netvlad, None, opts(0));
    assert_eq!(s.best_head.flat_params(), start.head.flat_params());
    assert_ne!(s.head.flat_params(), start.head.flat_params());
}

// ---------------------------------------------------------------- imported heads

fn fixture(name: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/train")
        .join(name)
}

fn unit(v: Vec<f64>) -> Vec<f64> {
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt().max(1e-12);
    v.into_iter().map(|x| x / n).collect()
}

#[test]
fn imported_heads_give_the_checkpoint_formula() {
    // NetVLAD: DVGB's forward written out (F.normalize, conv, softmax, residuals, intra, L2).
    let sd = load_pth(&fixture("dvgb_netvlad.pth")).unwrap();
    let head = head_from_state_dict(&sd).unwrap().expect("a head");
    let cent = &sd["model_state_dict.module.aggregation.centroids"];
    let conv = &sd["model_state_dict.module.aggregation.conv.weight"];
    assert_eq!(conv.shape, vec![3, 4, 1, 1]);
    let map = random_map(4, 3, None, 1.0);
    let (k, c) = (3, 4);
    let mut vlad = vec![0.0f64; k * c];
    for l in 0..9 {
        let x = unit((0..c).map(|ch| map.data[ch * 9 + l] as f64).collect());
        let logits: Vec<f64> = (0..k)
            .map(|j| (0..c).map(|i| conv.data[j * c + i] as f64 * x[i]).sum())
            .collect();
        let z: f64 = logits.iter().map(|v| v.exp()).sum();
        for j in 0..k {
            for i in 0..c {
                vlad[j * c + i] += logits[j].exp() / z * (x[i] - cent.data[j * c + i] as f64);
            }
        }
    }
    let want = unit(vlad.chunks(c).flat_map(|r| unit(r.to_vec())).collect());
    let got = head.aggregate(&map).unwrap();
    for (g, w) in got.iter().zip(&want) {
        assert!((*g as f64 - w).abs() < 1e-5, "{got:?} vs {want:?}");
    }
    // GeM + FC (before_pool): L2Norm, GeM p=2.5, Linear, L2Norm.
    let sd = load_pth(&fixture("dvgb_gemfc.pth")).unwrap();
    let head = head_from_state_dict(&sd).unwrap().expect("a head");
    let Aggregator::Gem(Gem {
        p, l2, fc: Some(_), ..
    }) = &head
    else {
        panic!("{head:?}")
    };
    assert_eq!((*p, *l2), (2.5, L2Mode::BeforePool));
    let w = &sd["model_state_dict.aggregation.1.weight"];
    let b = &sd["model_state_dict.aggregation.1.bias"];
    let locals: Vec<Vec<f64>> = (0..9)
        .map(|l| unit((0..c).map(|ch| map.data[ch * 9 + l] as f64).collect()))
        .collect();
    let pooled: Vec<f64> = (0..c)
        .map(|ch| {
            (locals
                .iter()
                .map(|x| x[ch].max(1e-6).powf(2.5))
                .sum::<f64>()
                / 9.0)
                .powf(1.0 / 2.5)
        })
        .collect();
    let h: Vec<f64> = (0..3)
        .map(|o| {
            b.data[o] as f64
                + (0..c)
                    .map(|i| w.data[o * c + i] as f64 * pooled[i])
                    .sum::<f64>()
        })
        .collect();
    let want = unit(h);
    let got = head.aggregate(&map).unwrap();
    assert_eq!(got.len(), 3);
    for (g, w) in got.iter().zip(&want) {
        assert!((*g as f64 - w).abs() < 1e-5, "{got:?} vs {want:?}");
    }
    // A checkpoint without aggregation parameters has no head.
    let zoo = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/zoo/legacy.pth");
    assert!(head_from_state_dict(&load_pth(&zoo).unwrap())
        .unwrap()
        .is_none());
}

// ---------------------------------------------------------------- the CLI

#[test]
fn train_resume_index_with_the_head_and_errors() {
    let root = tmp("cli");
    let (city, model) = tiny_training_setup(&root, "train,val,test");
    for split in ["train", "val", "test"] {
        assert!(city.join("images").join(split).join("queries").is_dir());
    }
    let head = root.join("nv.head.json");
    let base = train_args(&model, &city, &head);
    let out = ok(&[&base[..], &["--aggregator", "netvlad"], &TRAIN_SMALL[..]].concat());
    assert!(
        out.contains("netvlad(k=4): 2 epochs") && out.contains("test split (12 queries)"),
        "{out}"
    );
    let log_path = root.join("nv.head.json.log.jsonl");
    let lines = |p: &Path| {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(String::from)
            .collect::<Vec<_>>()
    };
    let log = lines(&log_path);
    assert_eq!(log.len(), 3, "{log:?}");
    let first: serde_json::Value = serde_json::from_str(&log[0]).unwrap();
    assert_eq!(first["epoch"], 1);
    assert!(first["loss"].as_f64().unwrap().is_finite() && first["triplets"] == 3 * 12);
    assert!(log[2].starts_with("{\"test\""), "{}", log[2]);
    // --resume continues at epoch 3.
    let more = [
        &base[..],
        &["--aggregator", "netvlad", "--resume"],
        &TRAIN_SMALL[..11],
        &["3", "--lr", "1e-2"],
    ]
    .concat();
    ok(&more);
    let log = lines(&log_path);
    let third: serde_json::Value = serde_json::from_str(log.last().unwrap()).unwrap();
    assert_eq!(third["epoch"], 3, "{log:?}");
    // A state whose optimiser moments belong to other parameters is refused, naming the
    // first that differs, and nothing is trained or written.
    let state_path = vgloc::train::state_path(&head);
    let saved = std::fs::read_to_string(&state_path).unwrap();
    let mut state: serde_json::Value = serde_json::from_str(&saved).unwrap();
    state[1]["optimizer"]["layout"]["slots"][0]["name"] = "head.renamed".into();
    std::fs::write(&state_path, state.to_string()).unwrap();
    let head_before = std::fs::read(&head).unwrap();
    let e = fails(&more);
    assert!(
        e.contains("--resume")
            && e.contains("parameter 0 is head.renamed there, head.assignment here"),
        "{e}"
    );
    assert_eq!(std::fs::read(&head).unwrap(), head_before);
    std::fs::write(&state_path, saved).unwrap();
    // The head builds a database that eval and the sequence commands use as they are.
    let db = root.join("nv.vgdb");
    index_and_eval_with_head(&model, &head, &city, &db);
    head_describes_sequences(&model, &head, &city, &root);
    gem_fc_trains_and_indexes(&model, &city, &root);
    todays_heads_train_index_and_eval(&model, &city, &root);
    training_and_head_errors(&model, &city, &root, &head, &base);
    let _ = std::fs::remove_dir_all(&root);
}

/// A head trained on single images is SeqVLAD's head for sequences (thesis §6.8): the
/// sequence database carries its centroids, and eval matches sequences with it.
fn head_describes_sequences(model: &Path, head: &Path, city: &Path, root: &Path) {
    let seq = root.join("nv-seq.vgdb");
    let seq_args = [
        "--seq-len",
        "3",
        "--seq-order-field",
        "7",
        "--seq-max-gap",
        "40",
    ];
    let index_seq = [
        &["index", "--model", s(model), "--head", s(head)][..],
        &["--database", s(city), "--out", s(&seq)],
        &seq_args,
    ]
    .concat();
    let (built, _, err) = vg(&index_seq);
    assert!(built && err.contains("seqvlad sequences"), "{err}");
    let seq_db = vgloc::sequence::SeqDatabase::load(&seq).unwrap();
    let trained: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(head).unwrap()).unwrap();
    let pipeline = serde_json::to_value(&seq_db.db.meta.pipeline).unwrap();
    assert!(
        pipeline
            .to_string()
            .contains(&trained["aggregator"]["centroids"].as_array().unwrap()[0].to_string()),
        "the sequence database does not carry the trained centroids"
    );
    let eval = ok(&[
        &["eval", "--db", s(&seq), "--queries", s(city)][..],
        &seq_args,
    ]
    .concat());
    assert!(eval.contains("seq2seq") && eval.contains("R@1"), "{eval}");
}

/// GeM + FC trains, and its head indexes and evaluates.
fn gem_fc_trains_and_indexes(model: &Path, city: &Path, root: &Path) {
    let gem = root.join("gem.head.json");
    let gem_args = [
        "train",
        "--model",
        s(model),
        "--dataset",
        s(city),
        "--out",
        s(&gem),
        "--aggregator",
        "gem",
        "--fc-dim",
        "16",
        "--no-test",
    ];
    let out = ok(&[&gem_args[..], &TRAIN_SMALL[4..]].concat());
    assert!(out.contains("gem(p="), "{out}");
    let gdb = root.join("gem.vgdb");
    ok(&[
        "index",
        "--model",
        s(model),
        "--head",
        s(&gem),
        "--database",
        s(city),
        "--out",
        s(&gdb),
    ]);
    assert!(ok(&["eval", "--db", s(&gdb), "--queries", s(city)]).contains("R@1"));
}

/// The heads of issue 33 go everywhere a head goes: each trains with the multi-similarity
/// loss over place batches, its head file indexes a database (of images, and of sequences
/// by CAT or the mean of its frame descriptors), and eval ranks with it.
fn todays_heads_train_index_and_eval(model: &Path, city: &Path, root: &Path) {
    let heads: [(&str, &[&str], &str); 4] = [
        (
            "boq",
            &[
                "--boq-proj-channels",
                "64",
                "--boq-queries",
                "4",
                "--boq-rows",
                "2",
            ],
            "boq(proj=64,q=4,layers=2,rows=2)",
        ),
        (
            "salad",
            &[
                "--salad-cluster-dim",
                "8",
                "--salad-token-dim",
                "4",
                "--salad-hidden",
                "16",
                "--salad-out-dim",
                "12",
            ],
            "salad(4x8+4→12)",
        ),
        (
            "mixvpr",
            &[
                "--out-channels",
                "8",
                "--mixvpr-rows",
                "2",
                "--mixvpr-depth",
                "1",
            ],
            "mixvpr(8x2",
        ),
        ("convap", &["--out-channels", "8"], "convap(out=8,2x2)"),
    ];
    for (kind, sizes, label) in heads {
        let head = root.join(format!("{kind}-ms.head.json"));
        let train = [
            &[
                "train",
                "--model",
                s(model),
                "--dataset",
                s(city),
                "--out",
                s(&head),
            ][..],
            &[
                "--aggregator",
                kind,
                "--loss",
                "multi-similarity",
                "--no-test",
            ],
            &["--train-batch-size", "2", "--images-per-place", "2"],
            sizes,
            &TRAIN_SMALL[..12],
            &["--lr", "1e-3"],
        ]
        .concat();
        let out = ok(&train);
        assert!(out.contains(label), "{kind}: {out}");
        let log = std::fs::read_to_string(format!("{}.log.jsonl", head.display())).unwrap();
        assert!(log.contains("\"pairs\""), "{kind}: {log}");
        let db = root.join(format!("{kind}-ms.vgdb"));
        ok(&[
            "index",
            "--model",
            s(model),
            "--head",
            s(&head),
            "--database",
            s(city),
            "--out",
            s(&db),
        ]);
        let eval = ok(&["eval", "--db", s(&db), "--queries", s(city)]);
        assert!(
            eval.contains("R@1") && eval.contains(label),
            "{kind}: {eval}"
        );
        frames_make_sequences(model, &head, city, root, kind);
    }
}

/// `head`'s frame descriptors make sequence descriptors (CAT for BoQ and MixVPR, the mean
/// for the others) that `eval` matches as sequences.
fn frames_make_sequences(model: &Path, head: &Path, city: &Path, root: &Path, kind: &str) {
    let seq_agg = if kind == "boq" || kind == "mixvpr" {
        "cat"
    } else {
        "mean"
    };
    let seq_args = [
        "--seq-len",
        "3",
        "--seq-order-field",
        "7",
        "--seq-max-gap",
        "40",
    ];
    let seq_db = root.join(format!("{kind}-ms-seq.vgdb"));
    ok(&[
        &[
            "index",
            "--model",
            s(model),
            "--head",
            s(head),
            "--database",
            s(city),
        ][..],
        &["--out", s(&seq_db), "--seq-aggregator", seq_agg],
        &seq_args,
    ]
    .concat());
    let eval = ok(&[
        &["eval", "--db", s(&seq_db), "--queries", s(city)][..],
        &seq_args,
    ]
    .concat());
    assert!(
        eval.contains("seq2seq") && eval.contains("R@1"),
        "{kind} {seq_agg}: {eval}"
    );
}

/// The errors a user can hit: no train/val splits, no hard positive, nothing to train, a
/// head used with another backbone or other feature sizes.
fn training_and_head_errors(model: &Path, city: &Path, root: &Path, head: &Path, base: &[&str]) {
    // A dataset with only a test split:
    let plain = root.join("plain");
    synth(&plain, "4", ["64", "96"], "1");
    let e = fails(&[
        "train",
        "--model",
        s(model),
        "--dataset",
        s(&plain),
        "--out",
        s(&root.join("x.json")),
        "--aggregator",
        "gem",
    ]);
    assert!(e.contains("needs train and val splits"), "{e}");
    // Loop options that cannot run are refused before any map is cached: here the dataset
    // (a test split only) is never read.
    let e = fails(&[
        "train",
        "--model",
        s(model),
        "--dataset",
        s(&plain),
        "--out",
        s(&root.join("x.json")),
        "--aggregator",
        "gem",
        "--queries-per-epoch",
        "200",
        "--cache-refresh-rate",
        "1000",
    ]);
    assert!(
        e.contains("--queries-per-epoch (200) must be a multiple of --cache-refresh-rate (1000)"),
        "{e}"
    );
    // No hard positive within 0.01 m:
    let e = fails(
        &[
            base,
            &["--aggregator", "gem", "--train-positives-dist", "0.01"],
        ]
        .concat(),
    );
    assert!(
        e.contains("no training query has a database image within 0.01 m"),
        "{e}"
    );
    // A pooling without parameters:
    let e = fails(&[base, &["--aggregator", "mac"]].concat());
    assert!(e.contains("no parameters to train"), "{e}");
    // A head used with another backbone, or with other feature sizes:
    let other = root.join("other");
    ok(&["models", "build", "tiny", "--out", s(&other), "--seed", "9"]);
    let e = fails(&[
        "index",
        "--model",
        s(&other.join("tiny.onnx")),
        "--head",
        s(head),
        "--database",
        s(city),
        "--out",
        s(&root.join("y.vgdb")),
    ]);
    assert!(
        e.contains("trained on the features of a model with sha256"),
        "{e}"
    );
    let mut file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(head).unwrap()).unwrap();
    file["model_sha256"] = serde_json::Value::Null;
    file["channels"] = 32.into();
    let vlad = &mut file["aggregator"];
    vlad["channels"] = 32.into();
    let cut =
        |v: &serde_json::Value| serde_json::Value::from(v.as_array().unwrap()[..4 * 32].to_vec());
    vlad["centroids"] = cut(&vlad["centroids"]);
    vlad["assignment"] = cut(&vlad["assignment"]);
    let bad = root.join("bad.head.json");
    std::fs::write(&bad, file.to_string()).unwrap();
    let e = fails(&[
        "index",
        "--model",
        s(model),
        "--head",
        s(&bad),
        "--database",
        s(city),
        "--out",
        s(&root.join("z.vgdb")),
    ]);
    assert!(e.contains("32") && e.contains("64 channels"), "{e}");
}

/// A benchmark checkpoint (ResNet-18 conv4 + NetVLAD, written without PyTorch by
/// tests/fixtures/train/make_dvgb_resnet18.py) runs end to end: `models build --weights`
/// writes the backbone and the head, `index --head` and `eval` use them as they are.
#[test]
fn a_benchmark_resnet18_netvlad_checkpoint_runs_end_to_end() {
    let root = tmp("dvgb18");
    let ckpt = root.join("dvgb.pth");
    let script = fixture("make_dvgb_resnet18.py");
    match std::process::Command::new("python3")
        .arg(&script)
        .arg(&ckpt)
        .arg("8")
        .status()
    {
        Ok(st) => assert!(st.success(), "{} failed", script.display()),
        Err(e) => {
            eprintln!("SKIPPED: python3 is needed to write the checkpoint ({e})");
            return;
        }
    }
    let models = root.join("models");
    let out = ok(&[
        "models",
        "build",
        "resnet18-conv4",
        "--weights",
        s(&ckpt),
        "--out",
        s(&models),
        "--resize",
        "64",
        "96",
    ]);
    let (model, head) = (
        models.join("resnet18-conv4.onnx"),
        models.join("resnet18-conv4.head.json"),
    );
    assert!(out.contains("wrote the checkpoint's head"), "{out}");
    // The head file holds the checkpoint's own tensors.
    let sd = load_pth(&ckpt).unwrap();
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&head).unwrap()).unwrap();
    let floats = |v: &serde_json::Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    let agg = &file["aggregator"];
    assert_eq!(
        (agg["clusters"].as_u64(), agg["channels"].as_u64()),
        (Some(8), Some(256))
    );
    assert_eq!(
        floats(&agg["centroids"]),
        sd["model_state_dict.module.aggregation.centroids"].data
    );
    assert_eq!(
        floats(&agg["assignment"]),
        sd["model_state_dict.module.aggregation.conv.weight"].data
    );
    let city = root.join("city");
    synth(&city, "8", ["64", "96"], "3");
    let db = root.join("r18-nv.vgdb");
    index_and_eval_with_head(&model, &head, &city, &db);
    let meta = vgloc::index::Database::load(&db).unwrap().meta;
    assert_eq!(meta.dim, 8 * 256);
    let _ = std::fs::remove_dir_all(&root);
}

/// `vgloc index --head HEAD` over `dataset` into `db`, then `vgloc eval` of it on the same
/// dataset's queries (which must report Recall@N).
fn index_and_eval_with_head(model: &Path, head: &Path, dataset: &Path, db: &Path) {
    ok(&[
        "index",
        "--model",
        s(model),
        "--head",
        s(head),
        "--database",
        s(dataset),
        "--out",
        s(db),
    ]);
    let eval = ok(&["eval", "--db", s(db), "--queries", s(dataset)]);
    assert!(eval.contains("R@1"), "{eval}");
}
