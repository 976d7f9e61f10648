//! What survives against a real Milvus Standalone (`deploy/milvus-netns.sh`, which also
//! gives `VGLOC_TEST_MILVUS_CTL` to stop and start it): a `vgloc serve` replica killed
//! with SIGKILL right after an add loses nothing (the other replica and a restarted one
//! find the image), Milvus stopped and started again loses nothing either, and meanwhile
//! `/readyz` and `/localize` answer 503 while `/healthz` stays 200. Also the same with
//! the connection to Milvus cut by a forwarder. The tests take turns, alone (`own_turn`, also
//! against `milvus.rs`'s tests in this binary): stopping Milvus would fail whichever other
//! test runs at the time.
//!
//! Without `VGLOC_TEST_MILVUS` every test prints why it skips and passes.

use crate::common;

use common::child::ChildServer;
use common::{http::*, milvus::*, server::*};
use std::net::SocketAddr;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Polls `/readyz` until it answers `status` (bounded).
fn readyz_becomes(addr: SocketAddr, status: u16) -> Reply {
    let t = Instant::now();
    loop {
        let r = get(addr, "/readyz");
        if r.status == status {
            return r;
        }
        assert!(
            t.elapsed() < Duration::from_secs(90),
            "/readyz stayed {} ({})",
            r.status,
            r.text()
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// Waits (bounded) until `server`'s top candidate for `jpeg` is `id`; returns the wait.
fn finds(server: SocketAddr, jpeg: &[u8], id: u64, who: &str) -> Duration {
    let t = Instant::now();
    loop {
        let top = localize_ok(server, "?k=1", "image/jpeg", jpeg)["candidates"][0].clone();
        if top["id"] == id {
            assert_eq!(top["path"], "uploaded/kept.jpg", "{who}: {top}");
            assert_eq!(top["utm_north"], 4567890.25, "{who}: {top}");
            eprintln!("{who} found the image after {:?}", t.elapsed());
            return t.elapsed();
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "{who} never found image {id} (top: {top})"
        );
        std::thread::sleep(Duration::from_millis(250));
    }
}

/// Runs `$VGLOC_TEST_MILVUS_CTL action` (`stop` or `start`).
fn milvus_ctl(ctl: &str, action: &str) {
    let t = Instant::now();
    let status = std::process::Command::new(ctl)
        .arg(action)
        .status()
        .unwrap();
    assert!(status.success(), "{ctl} {action}: {status}");
    eprintln!("Milvus {action}: {:?}", t.elapsed());
}

#[test]
fn killing_a_replica_or_restarting_milvus_loses_nothing() {
    let Some(addr) = milvus() else { return };
    let Some(ctl) = std::env::var("VGLOC_TEST_MILVUS_CTL").ok() else {
        eprintln!("SKIP: VGLOC_TEST_MILVUS_CTL is not set (deploy/milvus-netns.sh sets it)");
        return;
    };
    let _turn = own_turn();
    let f = fixture();
    let (u, _) = pushed(&addr, "vgloc_t_kill", Some("Flat"));
    let dir = common::tmp("kill");
    let env = [("VGLOC_ADMIN_TOKEN", TOKEN)];
    let mut a = ChildServer::start(&u, &env, &dir.join("a.log"));
    let b = ChildServer::start(&u, &env, &dir.join("b.log"));
    let jpeg = read(&f.queries[7]);
    let zone = zone();
    let mut parts = position("123456.5", "4567890.25", &zone);
    parts.extend([
        Part::Text("name", "kept.jpg"),
        Part::File("image", "x.jpg", &jpeg),
    ]);
    let r = add(a.addr, &parts);
    assert_eq!(r.status, 201, "{}", r.text());
    let id = r.json()["id"].as_u64().unwrap();
    // The 201 means Milvus has the row: replica A may die at once.
    a.child.kill().unwrap();
    a.child.wait().unwrap();
    assert!(!a.running());
    finds(b.addr, &jpeg, id, "replica B, after A was killed");
    let a2 = ChildServer::start(&u, &env, &dir.join("a2.log"));
    finds(a2.addr, &jpeg, id, "replica A, restarted");
    assert_eq!(images(a2.addr), f.db.len() as u64 + 1);

    // Milvus stops cleanly: the replicas stay up and say that the database is away.
    milvus_ctl(&ctl, "stop");
    for r in [b.addr, a2.addr] {
        let ready = readyz_becomes(r, 503);
        assert_eq!(ready.code(), "database_unavailable", "{}", ready.text());
        let l = post(r, "/localize?k=5", Some("image/jpeg"), &jpeg);
        assert_eq!(l.status, 503, "{}", l.text());
        assert_eq!(l.code(), "database_unavailable");
        assert_eq!(
            get(r, "/healthz").status,
            200,
            "the process itself stays up"
        );
    }
    // A replica started while Milvus is away fails with the reason.
    let (ok, _, err) = common::vg(&[
        "serve",
        "--bind",
        "127.0.0.1:0",
        "--db",
        u.to_str().unwrap(),
    ]);
    assert!(
        !ok && err.contains("does not answer") && !err.contains("panicked"),
        "{err}"
    );
    // Milvus starts again on the same data: both replicas recover, the image is still there.
    milvus_ctl(&ctl, "start");
    let t = Instant::now();
    for r in [b.addr, a2.addr] {
        readyz_becomes(r, 200);
    }
    eprintln!(
        "replicas ready again {:?} after Milvus listened",
        t.elapsed()
    );
    finds(b.addr, &jpeg, id, "replica B, after Milvus restarted");
    finds(a2.addr, &jpeg, id, "replica A, after Milvus restarted");
    // Otherwise the rankings are the file's (the added image aside).
    let base = read(&f.queries[0]);
    let got: Vec<u64> = ids(&localize_ok(b.addr, "?k=6", "image/jpeg", &base))
        .into_iter()
        .filter(|&i| i != id)
        .take(5)
        .collect();
    assert_eq!(
        got,
        ids(&localize_ok(main_server(), "?k=5", "image/jpeg", &base))
    );
}

/// A TCP forwarder to Milvus that can be cut (open connections shut, new ones refused at
/// once) and restored: Milvus "going away" without stopping it.
struct Forwarder {
    addr: SocketAddr,
    up: std::sync::Arc<std::sync::atomic::AtomicBool>,
    open: std::sync::Arc<Mutex<Vec<std::net::TcpStream>>>,
}

impl Forwarder {
    fn to(target: &str) -> Forwarder {
        use std::sync::atomic::Ordering;
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let addr = listener.local_addr().unwrap();
        let f = Forwarder {
            addr,
            up: Default::default(),
            open: Default::default(),
        };
        f.up.store(true, Ordering::SeqCst);
        let (up, open, target) = (f.up.clone(), f.open.clone(), target.to_string());
        std::thread::spawn(move || {
            for client in listener.incoming().flatten() {
                let server = match std::net::TcpStream::connect(&target) {
                    Ok(s) if up.load(Ordering::SeqCst) => s,
                    _ => continue, // dropped: the client sees the connection close
                };
                let mut list = open.lock().unwrap();
                list.push(client.try_clone().unwrap());
                list.push(server.try_clone().unwrap());
                for (mut from, mut to) in [
                    (client.try_clone().unwrap(), server.try_clone().unwrap()),
                    (server, client),
                ] {
                    std::thread::spawn(move || {
                        let _ = std::io::copy(&mut from, &mut to);
                        let _ = to.shutdown(std::net::Shutdown::Both);
                    });
                }
            }
        });
        f
    }

    fn cut(&self) {
        self.up.store(false, std::sync::atomic::Ordering::SeqCst);
        for s in self.open.lock().unwrap().drain(..) {
            let _ = s.shutdown(std::net::Shutdown::Both);
        }
    }

    fn restore(&self) {
        self.up.store(true, std::sync::atomic::Ordering::SeqCst);
    }
}

#[test]
fn readyz_is_503_while_the_connection_is_cut_and_200_when_it_is_back() {
    let Some(addr) = milvus() else { return };
    let _turn = own_turn();
    let f = fixture();
    pushed(&addr, "vgloc_t_away", Some("Flat"));
    let fwd = Forwarder::to(&addr);
    let server = start(test_config_for(&url(&fwd.addr.to_string(), "vgloc_t_away")));
    let body = read(&f.queries[0]);
    let t = Instant::now();
    while images(server) != f.db.len() as u64 {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "the push never became visible"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    let want = ids(&localize_ok(main_server(), "?k=5", "image/jpeg", &body));
    assert_eq!(ids(&localize_ok(server, "?k=5", "image/jpeg", &body)), want);
    fwd.cut();
    let r = readyz_becomes(server, 503);
    assert_eq!(r.code(), "database_unavailable", "{}", r.text());
    let r = post(server, "/localize?k=5", Some("image/jpeg"), &body);
    assert_eq!(r.status, 503, "{}", r.text());
    assert_eq!(r.code(), "database_unavailable");
    assert_eq!(
        get(server, "/healthz").status,
        200,
        "the process itself stays up"
    );
    fwd.restore();
    readyz_becomes(server, 200);
    assert_eq!(ids(&localize_ok(server, "?k=5", "image/jpeg", &body)), want);
}
