//! End-to-end runs of the real `vgloc` binary: synthetic city → tiny ONNX model run by
//! tract → index → eval, and the errors a user gets for bad input.

use crate::common;

use common::{build_tiny, fails, ok, s, synth, tmp};

#[test]
fn synth_index_eval_end_to_end() {
    let dir = tmp("e2e");
    let city = dir.join("city");
    synth(&city, "30", ["96", "128"], "5");
    let models = dir.join("models");
    build_tiny(&models);
    let model = models.join("tiny.onnx");
    assert!(model.exists() && models.join("tiny.json").exists());
    // MixVPR untrained: its weights are sized by the map's height and width, which the
    // sampled locations NetVLAD clusters once gave it (1×48) instead of 6×8.
    for agg in ["gem", "netvlad", "mixvpr"] {
        let db = dir.join(format!("{agg}.vgdb"));
        let mut args = vec![
            "index",
            "--model",
            s(&model),
            "--aggregator",
            agg,
            "--database",
            s(&city),
            "--out",
            s(&db),
        ];
        args.extend(["--resize", "96", "128", "--clusters", "8"]);
        ok(&args);
        let json = dir.join(format!("{agg}.json"));
        let csv = dir.join(format!("{agg}.csv"));
        let table = ok(&[
            "eval",
            "--db",
            s(&db),
            "--queries",
            s(&city),
            "--recall",
            "1,5",
            "--json",
            s(&json),
            "--predictions",
            s(&csv),
        ]);
        assert!(table.contains("R@1") && table.contains("R@5"), "{table}");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let r1 = v["recall_at"]["1"].as_f64().unwrap();
        let r5 = v["recall_at"]["5"].as_f64().unwrap();
        assert!((0.0..=100.0).contains(&r1) && r5 >= r1, "{v}");
        let nq = v["num_queries"].as_u64().unwrap() as usize;
        assert_eq!(nq, 30);
        assert!(v["num_database"].as_u64().unwrap() > 30);
        let dim = v["descriptor_dim"].as_u64().unwrap() as usize;
        assert_eq!(
            v["db_memory_bytes"].as_u64().unwrap() as usize,
            dim * 4 * v["num_database"].as_u64().unwrap() as usize
        );
        for key in ["extraction_ms_per_image", "matching_ms_per_query"] {
            assert!(v[key].as_f64().unwrap() > 0.0, "{key}: {v}");
        }
        // The protocol: the input the database was built at, how it was reached, the
        // normalisation and the model file's hash.
        let p = &v["protocol"];
        assert_eq!(p["input_size"], serde_json::json!([96, 128]), "{p}");
        assert_eq!(p["fit"]["kind"], "resize", "{p}");
        assert_eq!(p["mean"].as_array().unwrap().len(), 3, "{p}");
        let sha = vgloc::model::zoo::sha256_file(&model).unwrap();
        assert_eq!(p["model_sha256"], sha.as_str(), "{p}");
        assert!(table.contains("protocol: resize to 96×128"), "{table}");
        let rows = std::fs::read_to_string(&csv).unwrap();
        assert_eq!(
            rows.lines().count(),
            1 + nq * 5,
            "one row per query and rank"
        );
        // `vgloc eval ... | head -0`: the reader is gone before the table is printed.
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_vgloc"))
            .args(["eval", "--db", s(&db), "--queries", s(&city)])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success() && !err.contains("panicked"), "{err}");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_gets_a_clear_error() {
    let dir = tmp("bad");
    let folder = dir.join("imgs");
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::write(folder.join("holiday.jpg"), b"not really").unwrap();
    let models = dir.join("models");
    build_tiny(&models);
    let model = models.join("tiny.onnx");
    let db = dir.join("x.vgdb");
    let base = [
        "index",
        "--model",
        s(&model),
        "--aggregator",
        "gem",
        "--out",
        s(&db),
        "--database",
    ];
    let e = fails(&[&base[..], &[s(&folder)]].concat());
    assert!(
        e.contains("holiday.jpg") && e.contains("--skip-bad-names"),
        "{e}"
    );
    // Skipping leaves nothing: say so.
    let e = fails(&[&base[..], &[s(&folder), "--skip-bad-names"]].concat());
    assert!(e.contains("no geotagged images"), "{e}");
    // A geotagged but corrupt image names the file.
    std::fs::write(
        folder.join("@500001@4000002@33@T@@@.jpg"),
        b"\xff\xd8\xff garbage",
    )
    .unwrap();
    let e = fails(&[&base[..], &[s(&folder), "--skip-bad-names"]].concat());
    assert!(e.contains("@500001@4000002@33@T@@@.jpg"), "{e}");
    // A corrupt database file is refused.
    std::fs::write(&db, b"VGLOCDB\nrubbish").unwrap();
    let e = fails(&["eval", "--db", s(&db), "--queries", s(&folder)]);
    assert!(e.contains("truncated") || e.contains("checksum"), "{e}");
    let e = fails(&[
        "index",
        "--model",
        s(&dir.join("missing.onnx")),
        "--aggregator",
        "gem",
        "--database",
        s(&folder),
        "--out",
        s(&db),
    ]);
    assert!(e.contains("missing.onnx"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Every `--flag` shown in the README for a subcommand exists in that subcommand's parser.
#[test]
fn readme_flags_exist() {
    let readme =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/README.md")).unwrap();
    let mut checked = 0;
    for line in readme.lines().map(str::trim) {
        let Some(pos) = line.find("vgloc ") else {
            continue;
        };
        let words: Vec<&str> = line[pos + 6..].split_whitespace().collect();
        let mut sub: Vec<&str> = words
            .iter()
            .take_while(|w| w.chars().all(|c| c.is_ascii_lowercase() || c == '-'))
            .copied()
            .collect();
        sub.truncate(2);
        if sub.is_empty() {
            continue;
        }
        // `models import`, `bench run` are two-word subcommands; others are one word.
        if sub[0] != "models" && sub[0] != "bench" {
            sub.truncate(1);
        }
        let help = ok(&[&sub[..], &["--help"]].concat());
        for flag in words.iter().filter(|w| w.starts_with("--")) {
            let flag = flag.trim_matches(|c: char| !(c.is_ascii_alphanumeric() || c == '-'));
            assert!(
                help.contains(flag),
                "README shows `vgloc {} {flag}` but the parser has no such flag",
                sub.join(" ")
            );
            checked += 1;
        }
    }
    assert!(
        checked > 10,
        "only {checked} README flags found: is the README's usage section gone?"
    );
}
