//! `vgloc eval --model M --database D --queries Q`: the one-command evaluation users of
//! today's methods run (the database described in memory, nothing written), equal to
//! `index` then `eval`; and the prediction pictures beside it.

use crate::common;

use common::{build_tiny, fails, ok, s, synth, tmp};
use std::path::Path;

/// The recall table of an `eval --json` run.
fn recalls(json: &Path) -> serde_json::Value {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    v["recall_at"].clone()
}

#[test]
fn one_command_eval_equals_index_then_eval_and_draws_the_predictions() {
    let dir = tmp("folders");
    let city = dir.join("city");
    synth(&city, "20", ["96", "128"], "9");
    let models = dir.join("models");
    build_tiny(&models);
    let model = models.join("tiny.onnx");
    let db = dir.join("gem.vgdb");
    let agg = ["--aggregator", "gem"];
    let mut index = vec!["index", "--model", s(&model), "--database", s(&city)];
    index.extend(agg);
    index.extend(["--out", s(&db)]);
    ok(&index);
    let (saved, direct) = (dir.join("saved.json"), dir.join("direct.json"));
    ok(&[
        "eval",
        "--db",
        s(&db),
        "--queries",
        s(&city),
        "--json",
        s(&saved),
    ]);
    let pictures = dir.join("preds");
    let mut one = vec!["eval", "--model", s(&model), "--database", s(&city)];
    one.extend(agg);
    one.extend(["--queries", s(&city), "--json", s(&direct)]);
    one.extend(["--pictures", s(&pictures), "--pictures-top", "3"]);
    let table = ok(&one);
    assert!(table.contains("R@1"), "{table}");
    assert_eq!(recalls(&direct), recalls(&saved));
    let files = std::fs::read_dir(&dir).unwrap().count();
    assert_eq!(
        files, 6,
        "nothing but the two JSON files, the pictures and the inputs"
    );

    // One picture and one text file per query (20 ≤ the default limit of 100).
    let mut texts: Vec<_> = std::fs::read_dir(&pictures)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "txt"))
        .collect();
    texts.sort();
    assert_eq!(texts.len(), 20);
    // 96×128 images become 240×320 tiles: frame j starts at 8 + j·(320 + 24).
    let mut wrong = 0;
    for txt in &texts {
        let text = std::fs::read_to_string(txt).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert!(lines[0].starts_with("query ") && lines[1].starts_with("positives "));
        assert_eq!(lines.len(), 2 + 3, "{text}");
        let img = image::open(txt.with_extension("jpg")).unwrap().to_rgb8();
        assert_eq!(img.width(), 4 * (320 + 24) + 8);
        for (j, line) in lines[2..].iter().enumerate() {
            let verdict = line.rsplit(' ').next().unwrap();
            let p = img.get_pixel(8 + (j as u32 + 1) * 344 + 2, 10);
            let (r, g) = (p[0] as i32, p[1] as i32);
            match verdict {
                "positive" => assert!(g > r + 80, "{line}: frame {p:?}"),
                "wrong" => assert!(r > g + 80, "{line}: frame {p:?}"),
                other => panic!("{other}"),
            }
            wrong += usize::from(j == 0 && verdict == "wrong");
        }
    }
    // --pictures-only-wrong draws exactly the queries whose first prediction is wrong.
    let only = dir.join("wrong");
    let mut args = vec!["eval", "--db", s(&db), "--queries", s(&city)];
    args.extend(["--pictures", s(&only), "--pictures-only-wrong"]);
    ok(&args);
    let n = std::fs::read_dir(&only).unwrap().count();
    assert_eq!(n, 2 * wrong, "{wrong} wrong first predictions");

    // Flags that need the in-memory database, or the other way round, are named.
    let err = fails(&[
        "eval",
        "--db",
        s(&db),
        "--queries",
        s(&city),
        "--aggregator",
        "gem",
    ]);
    assert!(err.contains("--database"), "{err}");
    let err = fails(&["eval", "--database", s(&city), "--queries", s(&city)]);
    assert!(err.contains("--model"), "{err}");
    let mut args = vec!["eval", "--model", s(&model), "--database", s(&city)];
    args.extend(["--queries", s(&city), "--mode", "seq2im"]);
    let err = fails(&args);
    assert!(err.contains("sequence"), "{err}");
}
