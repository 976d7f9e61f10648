//! The geotag rules on the ways in that are not a form: file names at `vgloc index` / `add`
//! (an error naming the file and the rule, or a counted skip), and a database written before
//! the rules with a bad row: it loads and serves with a warning, `vgloc check` lists the
//! row and writes a copy without it. The form's cases: tests/server/server_admin.rs; Milvus adds:
//! tests/milvus/milvus.rs.

use crate::common;

use common::child::ChildServer;
use common::http::{localize_ok, read};
use common::server::fixture;
use common::{fails, fresh_dir, ok, s, tmp, vg};
use vgloc::index::Database;

/// A file whose name breaks a rule is an error naming it and the rule, at `index` and at
/// `add`; `--skip-bad-names` skips and counts it.
#[test]
fn bad_file_names_name_the_file_and_the_rule() {
    let f = fixture();
    let dir = fresh_dir(tmp("geotag-names"));
    let folder = dir.join("images");
    std::fs::create_dir_all(&folder).unwrap();
    let good = &f.db_images[0];
    std::fs::copy(good, folder.join(good.file_name().unwrap())).unwrap();
    // A 33T easting no zone holds, and lat/lon 0, 0 beside a 33T position.
    let bad = [
        ("@50@4641000@33@T@@@x@.jpg", "utm_east = 50: a UTM easting"),
        ("@291000@4641000@33@T@0@0@y@.jpg", "must agree within 25 m"),
    ];
    let db = dir.join("db.vgdb");
    let index = |extra: &[&str]| {
        let mut args = vec![
            "index",
            "--model",
            s(&f.model),
            "--aggregator",
            "gem",
            "--resize",
            "96",
            "128",
            "--database",
            s(&folder),
            "--out",
            s(&db),
        ];
        args.extend_from_slice(extra);
        vg(&args)
    };
    for (name, rule) in bad {
        std::fs::copy(good, folder.join(name)).unwrap();
        let (success, _, err) = index(&[]);
        assert!(!success);
        assert!(err.contains(name) && err.contains(rule), "{err}");
        let (success, _, err) = vg(&[
            "add",
            "--db",
            s(&f.db_path),
            "--images",
            s(&folder),
            "--out",
            s(&dir.join("added.vgdb")),
        ]);
        assert!(!success);
        assert!(err.contains(name) && err.contains(rule), "{err}");
        std::fs::remove_file(folder.join(name)).unwrap();
    }
    for (name, _) in bad {
        std::fs::copy(good, folder.join(name)).unwrap();
    }
    let (success, _, err) = index(&["--skip-bad-names"]);
    assert!(success, "{err}");
    assert!(err.contains("skipped 2 files"), "{err}");
    assert_eq!(Database::load(&db).unwrap().len(), 1);
}

/// An old database with an impossible row still loads and serves, with a warning naming the
/// row; `vgloc check` lists it (and fails), `--out` writes a copy without it that checks clean.
#[test]
fn an_old_database_with_a_bad_row_serves_and_check_finds_it() {
    let f = fixture();
    let dir = fresh_dir(tmp("geotag-old"));
    let mut db = f.db.clone();
    let n = db.len();
    // What an older version stored from `POST /v1/images` (no rule then).
    db.meta.records[3].tag.east = -6.01e16;
    db.meta.records[3].tag.north = f64::MAX;
    let old = dir.join("old.vgdb");
    db.save(&old).unwrap();
    assert_eq!(Database::load(&old).unwrap().len(), n, "it still loads");

    let log = dir.join("serve.log");
    let server = ChildServer::start(&old, &[], &log);
    let jpeg = read(&f.queries[0]);
    let v = localize_ok(server.addr, "?k=3", "image/jpeg", &jpeg);
    assert_eq!(v["candidates"].as_array().unwrap().len(), 3);
    drop(server);
    let logged = std::fs::read_to_string(&log).unwrap();
    assert!(
        logged.contains("row 3 holds an impossible geotag") && logged.contains("utm_east"),
        "{logged}"
    );

    let err = fails(&["check", "--db", s(&old)]);
    assert!(err.contains("1 bad rows"), "{err}");
    let (_, listed, _) = vg(&["check", "--db", s(&old)]);
    let rows: Vec<&str> = listed.lines().collect();
    assert_eq!(rows.len(), 2, "{listed}");
    assert!(
        rows[1].starts_with("3,") && rows[1].contains(",utm_east,-60100000000000000,"),
        "{listed}"
    );

    let clean = dir.join("clean.vgdb");
    ok(&["check", "--db", s(&old), "--out", s(&clean)]);
    let copy = Database::load(&clean).unwrap();
    assert_eq!(copy.len(), n - 1);
    assert_eq!(copy.index_type(), f.db.index_type());
    assert!(copy.meta.records.iter().all(|r| r.tag.check().is_ok()));
    assert_eq!(
        copy.meta.records[3], f.db.meta.records[4],
        "rows after it move up"
    );
    let listed = ok(&["check", "--db", s(&clean)]);
    assert_eq!(listed.lines().count(), 1, "{listed}");
}
