//! Searches never wait on writers: while `POST /v1/snapshot` is in progress (held there by
//! a snapshot target that takes its bytes only when the test reads them) and a
//! `POST /v1/images` is waiting or done, new `/localize` searches are answered. The real
//! `vgloc serve` binary, a child process (its temporary snapshot file name is known from
//! its pid).

use crate::common;

use common::child::ChildServer;
use common::{http::*, server::*};
use std::io::Read;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use vgloc::dataset::ImageRecord;
use vgloc::index::Database;

/// Searches sent while the snapshot is held.
const SEARCHES: usize = 20;

/// The fixture's database grown to `n` images by repeating its rows (a snapshot of it is
/// far larger than a pipe's 64 KB buffer, so the writer stays blocked until read).
fn big_database(path: &std::path::Path, n: usize) -> Database {
    let f = fixture();
    let mut db = f.db.clone();
    let base = f.db.descriptors();
    let rows = f.db.len();
    let dim = f.db.meta.dim;
    while db.len() < n {
        let i = db.len() % rows;
        let r = &f.db.meta.records[i];
        let rec = ImageRecord {
            path: format!("copy-{}/{}", db.len(), r.path.display()).into(),
            tag: r.tag.clone(),
        };
        db.add(vec![rec], &base[i * dim..(i + 1) * dim]).unwrap();
    }
    db.save(path).unwrap();
    db
}

#[test]
fn searches_are_answered_while_a_snapshot_is_written_and_an_add_waits() {
    let _alone = common::alone();
    let f = fixture();
    let dir = common::fresh_dir(f.dir.join("snapshot-reads"));
    let db_path = dir.join("big.vgdb");
    let db = big_database(&db_path, 3000);
    let snap = dir.join("snap.vgdb");
    let env = [
        ("VGLOC_ADMIN_TOKEN", TOKEN),
        ("VGLOC_SNAPSHOT_PATH", snap.to_str().unwrap()),
        ("VGLOC_MAX_CONCURRENT", "2"),
    ];
    let mut s = ChildServer::start(&db_path, &env, &dir.join("server.log"));
    let addr = s.addr;
    // The server's first atomic write goes to `.snap.vgdb.tmp-PID-0`: make it a FIFO, so
    // the snapshot blocks once the pipe is full, until the test reads.
    let fifo = dir.join(format!(".snap.vgdb.tmp-{}-0", s.child.id()));
    let made = std::process::Command::new("mkfifo").arg(&fifo).status();
    if !made.is_ok_and(|st| st.success()) {
        eprintln!("SKIP: mkfifo is not available");
        return;
    }
    let auth = bearer();
    let (snap_tx, snap_rx) = mpsc::channel();
    std::thread::spawn(move || {
        let r = post_with(addr, "/v1/snapshot", &[("Authorization", &auth)], b"");
        let _ = snap_tx.send(r);
    });
    // Opening the FIFO for reading returns once the server has opened it for writing.
    let (open_tx, open_rx) = mpsc::channel();
    let fifo2 = fifo.clone();
    std::thread::spawn(move || {
        let _ = open_tx.send(std::fs::File::open(&fifo2).unwrap());
    });
    let mut reader = open_rx
        .recv_timeout(Duration::from_secs(30))
        .expect("the snapshot never opened its temporary file");
    std::thread::sleep(Duration::from_millis(300));
    assert!(
        snap_rx.try_recv().is_err(),
        "the snapshot finished without being read"
    );
    // An add now: it needs to change the database the snapshot is writing.
    let (add_tx, add_rx) = mpsc::channel();
    let jpeg = read(&f.queries[1]);
    std::thread::spawn(move || {
        let z = zone();
        let mut parts = position("500100.5", "4000200.5", &z);
        parts.push(Part::File("image", "q.jpg", &jpeg));
        let _ = add_tx.send(add(addr, &parts));
    });
    std::thread::sleep(Duration::from_millis(300));
    // Searches, one after another, each timed.
    let (search_tx, search_rx) = mpsc::channel();
    let query = read(&f.queries[0]);
    std::thread::spawn(move || {
        for _ in 0..SEARCHES {
            let t = Instant::now();
            let r = post(addr, "/localize", Some("image/jpeg"), &query);
            if search_tx.send((r.status, t.elapsed())).is_err() {
                return;
            }
        }
    });
    let mut latencies = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(60);
    while latencies.len() < SEARCHES {
        let left = deadline.saturating_duration_since(Instant::now());
        match search_rx.recv_timeout(left) {
            Ok((status, t)) => {
                assert_eq!(
                    status, 200,
                    "a search during the snapshot answered {status} after {t:?}"
                );
                latencies.push(t);
            }
            Err(_) => break,
        }
    }
    let still_writing = snap_rx.try_recv().is_err();
    eprintln!(
        "{} of {SEARCHES} searches answered during the snapshot; latencies ms: {:?}",
        latencies.len(),
        latencies.iter().map(|d| d.as_millis()).collect::<Vec<_>>()
    );
    assert!(still_writing, "the snapshot ended while the searches ran");
    // The add went on too: it made a new version instead of waiting for the snapshot.
    let added = add_rx.recv_timeout(Duration::from_secs(5));
    assert!(
        snap_rx.try_recv().is_err(),
        "the snapshot ended during the add"
    );
    assert_eq!(
        latencies.len(),
        SEARCHES,
        "searches waited for the snapshot and the add"
    );
    // Release the snapshot: the bytes it wrote are one complete version of the database.
    let mut bytes = Vec::new();
    reader.read_to_end(&mut bytes).unwrap();
    let r = snap_rx.recv_timeout(Duration::from_secs(60)).unwrap();
    // A FIFO cannot be fsynced: this snapshot ends in an error after writing everything.
    eprintln!("snapshot into the FIFO: {} {}", r.status, r.code());
    let written = Database::from_bytes(&bytes).expect("a complete database was written");
    // The version current when the snapshot began, without the image added meanwhile.
    assert_eq!(written.len(), db.len());
    let added = added.expect("the add waited for the snapshot");
    assert_eq!(added.status, 201, "{}", added.text());
    assert_eq!(images(addr), db.len() as u64 + 1);
    assert!(s.running());
}

/// Online adds cost their insertion, not a copy of the database: 300 adds (4 clients at
/// once, searches beside them) to a 20,000-image database grow the server's memory by about
/// one copy of it (the standby), not by one per add. A copy per add grew the soak test's
/// server from 47 to 591 MiB.
#[test]
fn adds_to_a_large_database_do_not_grow_memory_per_add() {
    let _alone = common::alone();
    let f = fixture();
    let dir = common::fresh_dir(f.dir.join("adds-memory"));
    let db_path = dir.join("big.vgdb");
    let db = big_database(&db_path, 20_000);
    let file = std::fs::metadata(&db_path).unwrap().len();
    let env = [("VGLOC_ADMIN_TOKEN", TOKEN), ("VGLOC_MAX_CONCURRENT", "2")];
    let mut s = ChildServer::start(&db_path, &env, &dir.join("server.log"));
    let addr = s.addr;
    let query = read(&f.queries[0]);
    localize_ok(addr, "?k=3", "image/jpeg", &query);
    let before = s.rss();
    let adds: Vec<_> = (0..4)
        .map(|c| {
            let jpeg = read(&f.queries[c + 1]);
            std::thread::spawn(move || {
                let z = zone();
                for i in 0..75 {
                    let east = format!("{}.5", 501_000 + c * 100 + i);
                    let mut parts = position(&east, "4000200.5", &z);
                    parts.push(Part::File("image", "q.jpg", &jpeg));
                    assert_eq!(add(addr, &parts).status, 201);
                }
            })
        })
        .collect();
    let searcher = std::thread::spawn(move || {
        for _ in 0..100 {
            assert_eq!(
                post(addr, "/localize", Some("image/jpeg"), &query).status,
                200
            );
        }
    });
    for t in adds {
        t.join().unwrap();
    }
    searcher.join().unwrap();
    assert_eq!(images(addr), db.len() as u64 + 300);
    let grown = s.rss().saturating_sub(before);
    let peak = s.peak_rss().saturating_sub(before);
    eprintln!(
        "database file {:.1} MiB; RSS grew {:.1} MiB (peak +{:.1} MiB) over 300 adds",
        file as f64 / 1048576.0,
        grown as f64 / 1048576.0,
        peak as f64 / 1048576.0
    );
    // One standby copy and the vectors' doubling headroom, with room to spare; a copy per
    // add is 300 times the file.
    let bound = 3 * file + 32 * 1024 * 1024;
    assert!(
        grown < bound,
        "RSS grew {grown} bytes over 300 adds to a {file}-byte database (bound {bound})"
    );
    assert!(s.running());
}
