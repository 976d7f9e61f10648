//! Backpressure and lifecycle of the service: 429 when every slot is taken, 504 for a
//! stalled upload, and SIGTERM (on the real binary) letting the in-flight request finish.

use crate::common;

use common::{http::*, server::*, spec::*};
use std::io::Write;
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

#[test]
fn a_full_server_answers_429_and_recovers() {
    let f = fixture();
    let mut cfg = test_config();
    cfg.limits.max_concurrent = 1;
    cfg.limits.queue = 0;
    cfg.limits.request_timeout_ms = 600_000;
    let addr = start(cfg);
    let jpeg = read(&f.db_images[1]);
    // One request is admitted and holds the only slot while its upload is incomplete.
    let held = open_upload(addr, jpeg.len(), &jpeg[..100]);
    wait_metric(addr, "vgloc_localize_admitted", 1.0);
    let others: Vec<_> = (0..4)
        .map(|_| {
            let body = jpeg.clone();
            std::thread::spawn(move || post(addr, "/localize", Some("image/jpeg"), &body))
        })
        .collect();
    for t in others {
        let r = t.join().unwrap();
        assert_eq!(
            (r.status, r.code().as_str()),
            (429, "overloaded"),
            "{}",
            r.text()
        );
        assert_eq!(r.retry_after.as_deref(), Some("1"));
        conforms("post", Some("/localize"), &r);
    }
    assert_alive(addr);
    // The held request completes normally, and the slot comes back.
    let mut held = held;
    held.write_all(&jpeg[100..]).unwrap();
    let r = read_response(held);
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["candidates"][0]["id"], 1);
    localize_ok(addr, "", "image/jpeg", &jpeg);
    let m = get(addr, "/metrics").text();
    assert!(
        m.contains(
            "vgloc_http_requests_total{method=\"POST\",route=\"/localize\",status=\"429\"} 4"
        ),
        "{m}"
    );
}

#[test]
fn a_stalled_upload_times_out_with_504() {
    let f = fixture();
    let mut cfg = test_config();
    cfg.limits.request_timeout_ms = 300;
    let addr = start(cfg);
    let jpeg = read(&f.db_images[2]);
    let r = read_response(open_upload(addr, jpeg.len(), &jpeg[..10]));
    assert_eq!(
        (r.status, r.code().as_str()),
        (504, "timeout"),
        "{}",
        r.text()
    );
    conforms("post", Some("/localize"), &r);
    assert_alive(addr);
    wait_metric(addr, "vgloc_localize_admitted", 0.0);
}

#[test]
fn sigterm_lets_the_in_flight_request_finish() {
    let f = fixture();
    let log = std::fs::File::create(f.dir.join("sigterm.log")).unwrap();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_vgloc"))
        .args(["serve", "--bind", "127.0.0.1:0", "--db"])
        .arg(&f.db_path)
        .env("VGLOC_MAX_CONCURRENT", "1")
        .env("VGLOC_REQUEST_TIMEOUT_MS", "600000")
        .stdout(std::process::Stdio::piped())
        .stderr(log)
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.stdout.take().unwrap()),
        &mut line,
    )
    .unwrap();
    let addr: SocketAddr = line
        .trim()
        .strip_prefix("listening on http://")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .parse()
        .unwrap();
    wait_ready(addr);
    let jpeg = read(&f.db_images[5]);
    let mut held = open_upload(addr, jpeg.len(), &jpeg[..64]);
    wait_metric(addr, "vgloc_localize_admitted", 1.0);
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    // The listener closes once the signal is handled; the held request is still open.
    let mut closed = false;
    for _ in 0..1000 {
        if TcpStream::connect(addr).is_err() {
            closed = true;
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(closed, "the server kept accepting after SIGTERM");
    held.write_all(&jpeg[64..]).unwrap();
    let r = read_response(held);
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("post", Some("/localize"), &r);
    assert_eq!(r.json()["candidates"][0]["id"], 5);
    let mut status = None;
    for _ in 0..1000 {
        if let Some(s) = child.try_wait().unwrap() {
            status = Some(s);
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let Some(status) = status else {
        let _ = child.kill();
        panic!("the server did not exit after SIGTERM");
    };
    assert!(status.success(), "exit status {status}");
}
