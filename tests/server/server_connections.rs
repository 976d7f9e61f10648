//! The connection layer of the real `vgloc serve` binary (a child process), driven with raw
//! sockets on 127.0.0.1: header-read and idle timeouts, the bound on open connections,
//! prompt shutdown, hyper's own framing errors and early answers to large uploads.

use crate::common;

use common::child::ChildServer;
use common::{http::*, server::*};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

/// `GET path` on a fresh `Connection: close` socket (the tests' pooled client could hold
/// a connection the server has timed out, or take one of the few slots).
fn raw_get(addr: SocketAddr, path: &str) -> Reply {
    exchange(
        addr,
        &format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"),
    )
}

/// A socket to `addr` whose reads give up after a minute (a hung server fails the test).
fn connect(addr: SocketAddr) -> TcpStream {
    let c = TcpStream::connect(addr).unwrap();
    c.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    c
}

/// Sends `request` as it is on a fresh socket and reads the answer to the end.
fn exchange(addr: SocketAddr, request: &str) -> Reply {
    let mut c = connect(addr);
    c.write_all(request.as_bytes()).unwrap();
    read_response(c)
}

fn raw_metric(addr: SocketAddr, series: &str) -> f64 {
    let r = raw_get(addr, "/metrics");
    r.text()
        .lines()
        .find_map(|l| {
            l.strip_prefix(series)?
                .strip_prefix(' ')?
                .trim()
                .parse()
                .ok()
        })
        .unwrap_or_else(|| panic!("no {series} in /metrics"))
}

/// Reads until the server closes `s`: true on EOF or reset, false when it stayed open for
/// `limit` (the read timed out).
fn closed_within(s: &mut TcpStream, limit: Duration) -> bool {
    s.set_read_timeout(Some(limit)).unwrap();
    let mut buf = [0u8; 4096];
    loop {
        match s.read(&mut buf) {
            Ok(0) => return true,
            Ok(_) => continue,
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset => return true,
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                return false
            }
            Err(e) => panic!("reading: {e}"),
        }
    }
}

/// Reads one `Content-Length` framed answer from a keep-alive connection.
fn read_one(s: &mut TcpStream) -> Reply {
    let mut buf = Vec::new();
    let mut byte = [0u8; 1];
    while !buf.ends_with(b"\r\n\r\n") {
        assert_eq!(s.read(&mut byte).unwrap(), 1, "closed mid-head: {buf:?}");
        buf.push(byte[0]);
    }
    let head = String::from_utf8_lossy(&buf).to_string();
    let len: usize = head
        .lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            k.eq_ignore_ascii_case("content-length")
                .then(|| v.trim().parse().unwrap())
        })
        .expect("a content-length");
    let mut body = vec![0u8; len];
    s.read_exact(&mut body).unwrap();
    buf.extend_from_slice(&body);
    parse_response(buf)
}

fn open_fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd"))
        .unwrap()
        .count()
}

#[test]
fn half_sent_silent_and_idle_keep_alive_connections_are_closed() {
    let _alone = common::alone();
    let f = fixture();
    let env = [
        ("VGLOC_HEADER_READ_TIMEOUT_MS", "400"),
        ("VGLOC_IDLE_TIMEOUT_MS", "1500"),
    ];
    let s = ChildServer::start(&f.db_path, &env, &f.dir.join("timeouts.log"));
    let mut half = TcpStream::connect(s.addr).unwrap();
    half.write_all(b"GET /healthz HTT").unwrap();
    let mut silent = TcpStream::connect(s.addr).unwrap();
    let mut kept = TcpStream::connect(s.addr).unwrap();
    write!(kept, "GET /healthz HTTP/1.1\r\nHost: {}\r\n\r\n", s.addr).unwrap();
    kept.set_read_timeout(Some(Duration::from_secs(60)))
        .unwrap();
    assert_eq!(read_one(&mut kept).status, 200);
    // Far longer than both timeouts: still open then means no timeout at all.
    let limit = Duration::from_secs(30);
    assert!(
        closed_within(&mut half, limit),
        "a half request line stayed open"
    );
    assert!(
        closed_within(&mut silent, limit),
        "a silent connection stayed open"
    );
    assert!(
        closed_within(&mut kept, limit),
        "an idle keep-alive connection stayed open"
    );
    let closed = |reason: &str| {
        raw_metric(
            s.addr,
            &format!("vgloc_connections_closed_total{{reason=\"{reason}\"}}"),
        )
    };
    assert!(closed("header_timeout") >= 1.0);
    assert!(closed("idle_timeout") >= 2.0);
}

#[test]
fn connections_past_the_bound_wait_and_descriptors_stay_bounded() {
    let _alone = common::alone();
    let f = fixture();
    let env = [("VGLOC_MAX_CONNECTIONS", "4")];
    let mut s = ChildServer::start(&f.db_path, &env, &f.dir.join("bound.log"));
    let pid = s.child.id();
    let before = open_fds(pid);
    let held: Vec<TcpStream> = (0..4)
        .map(|_| TcpStream::connect(s.addr).unwrap())
        .collect();
    let mut waiting: Vec<TcpStream> = (0..24)
        .map(|_| {
            let mut c = TcpStream::connect(s.addr).unwrap();
            write!(
                c,
                "GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
            )
            .unwrap();
            c
        })
        .collect();
    // While every slot is held, a new connection gets no answer...
    waiting[0]
        .set_read_timeout(Some(Duration::from_secs(2)))
        .unwrap();
    let mut byte = [0u8; 1];
    let e = waiting[0].read(&mut byte).unwrap_err();
    assert!(
        matches!(
            e.kind(),
            std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
        ),
        "{e}"
    );
    // ...and is not accepted: the server's descriptors grew by at most the bound.
    let during = open_fds(pid);
    assert!(
        during <= before + 4,
        "{before} descriptors before, {during} with 28 clients"
    );
    drop(held);
    for c in waiting.drain(..) {
        c.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
        assert_eq!(read_response(c).status, 200);
    }
    assert!(s.running());
}

#[test]
fn sigterm_closes_idle_connections_at_once_and_finishes_requests_in_flight() {
    let _alone = common::alone();
    let f = fixture();
    // The grace period is the request timeout plus 5 s: 125 s here.
    let grace = Duration::from_secs(125);
    let env = [("VGLOC_REQUEST_TIMEOUT_MS", "120000")];
    let mut s = ChildServer::start(&f.db_path, &env, &f.dir.join("shutdown.log"));
    let mut half = TcpStream::connect(s.addr).unwrap();
    half.write_all(b"POST /localize HTTP/1.1\r\nHost: x\r\nContent-Le")
        .unwrap();
    let mut idle = TcpStream::connect(s.addr).unwrap();
    let jpeg = read(&f.db_images[5]);
    let mut held = open_upload(s.addr, jpeg.len(), &jpeg[..64]);
    for _ in 0..1000 {
        if raw_metric(s.addr, "vgloc_localize_admitted") == 1.0 {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let t0 = Instant::now();
    let killed = std::process::Command::new("kill")
        .args(["-TERM", &s.child.id().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    // The idle and the half-sent connections are closed without waiting for the grace.
    assert!(closed_within(&mut half, Duration::from_secs(60)));
    assert!(closed_within(&mut idle, Duration::from_secs(60)));
    held.write_all(&jpeg[64..]).unwrap();
    let r = read_response(held);
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["candidates"][0]["id"], 5);
    let status = loop {
        if let Some(st) = s.child.try_wait().unwrap() {
            break st;
        }
        assert!(
            t0.elapsed() < grace,
            "still running when the grace period ended"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "exit status {status}");
}

#[test]
fn hypers_own_framing_errors_are_an_empty_400_and_a_closed_connection() {
    let _alone = common::alone();
    // Documented in the README: hyper answers these before any route runs, with no hook
    // for a body, and closes (RFC 9112 section 6.3: the message framing is unknown).
    let f = fixture();
    let s = ChildServer::start(&f.db_path, &[], &f.dir.join("framing.log"));
    for bad in [
        "Content-Length: abc\r\n",
        "Content-Length: 5\r\nContent-Length: 6\r\n",
    ] {
        let r = exchange(
            s.addr,
            &format!(
                "POST /localize HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\n{bad}\r\nhello"
            ),
        );
        assert_eq!(r.status, 400, "{bad:?}");
        assert!(r.body.is_empty(), "{bad:?}: {}", r.text());
    }
    assert_alive(s.addr);
}

/// Sends a request head and a body of `len` bytes; every write must succeed (no EPIPE).
fn send_large(c: &mut TcpStream, path: &str, headers: &str, len: usize) {
    write!(
        c,
        "POST {path} HTTP/1.1\r\nHost: x\r\n{headers}Content-Length: {len}\r\n\r\n"
    )
    .unwrap();
    let chunk = vec![0x5Au8; 64 * 1024];
    let mut sent = 0;
    while sent < len {
        let n = chunk.len().min(len - sent);
        if let Err(e) = c.write_all(&chunk[..n]) {
            panic!("{path}: writing the body failed after {sent} of {len} bytes: {e}");
        }
        sent += n;
    }
}

#[test]
fn early_errors_to_large_uploads_are_read_by_the_client() {
    let _alone = common::alone();
    let f = fixture();
    let env = [
        ("VGLOC_MAX_BODY_BYTES", "8388608"),
        ("VGLOC_ADMIN_TOKEN", TOKEN),
    ];
    let s = ChildServer::start(&f.db_path, &env, &f.dir.join("early.log"));
    let four_mb = 4 << 20;
    let mut c = connect(s.addr);
    send_large(&mut c, "/localize", "Content-Type: text/plain\r\n", four_mb);
    let r = read_one(&mut c);
    assert_eq!(
        (r.status, r.code().as_str()),
        (415, "unsupported_media_type")
    );
    assert!(r.header("x-request-id").is_some());
    // The body was drained: the same connection answers the next request.
    write!(c, "GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
    assert_eq!(read_one(&mut c).status, 200);
    // 401 before any byte of the form is read, with the client closing afterwards.
    let mut c = connect(s.addr);
    let ct = "Content-Type: multipart/form-data; boundary=xyz\r\nConnection: close\r\n";
    send_large(&mut c, "/v1/images", ct, four_mb);
    let r = read_response(c);
    assert_eq!((r.status, r.code().as_str()), (401, "unauthorized"));
    // Over the body limit: refused from the declared length, and the answer says it closes.
    let r = exchange(
        s.addr,
        "POST /localize HTTP/1.1\r\nHost: x\r\nContent-Type: image/jpeg\r\nContent-Length: 9000000\r\n\r\n",
    );
    assert_eq!((r.status, r.code().as_str()), (413, "payload_too_large"));
    assert_eq!(r.header("connection"), Some("close"));
}
