//! Start-up and per-request identity of the real `vgloc serve` binary (a child process): a
//! model that panics or fails to load ends the process with the reason, a token file
//! others can read is refused, and every answer carries a request id that is in the log.

use crate::common;

use common::child::{serve_command, ChildServer};
use common::{http::*, server::*};
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};
use vgloc::model::onnx_build::{Builder, Conv2d, ConvSpec, InputShape};

/// Runs `vgloc serve` with `args` until it exits (at most 120 s); its status and log.
fn serve_until_exit(args: &[&str], env: &[(&str, &str)], log: &Path) -> (bool, String) {
    let mut child = serve_command(env, log)
        .args(args)
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "still running after 120 s; log:\n{}",
                std::fs::read_to_string(log).unwrap()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    (status.success(), std::fs::read_to_string(log).unwrap())
}

#[test]
fn a_model_that_panics_the_loader_ends_the_process_with_the_reason() {
    let _alone = common::alone();
    let f = fixture();
    // A real ONNX file a hostile party could hand over: a convolution with stride 0, on
    // which tract divides by zero while analysing the graph.
    let hostile = f.dir.join("stride0.onnx");
    let mut b = Builder::new("stride0", InputShape::nchw(Some(1), 3, None, None));
    let input = b.input_name();
    let y = b.conv(
        "c",
        &input,
        &Conv2d::zeros(8, 3, 3, 3, 1),
        &ConvSpec::new(3, 0, 1),
    );
    b.output(&y, Some(8));
    b.save(&hostile).unwrap();
    let db = f.db_path.to_str().unwrap();
    let log = f.dir.join("panic.log");
    // tract: onnxruntime (which `auto` may pick) refuses the file with an error instead.
    let (ok, text) = serve_until_exit(
        &["--db", db, "--model", hostile.to_str().unwrap()],
        &[("VGLOC_RUNTIME", "tract")],
        &log,
    );
    assert!(!ok, "exited with success; log:\n{text}");
    assert!(
        text.contains("start-up failed: loading the model and database panicked")
            && text.contains("divide by zero"),
        "{text}"
    );
    // A file that is no model at all: a load error, also the end of the process.
    let garbage = f.dir.join("garbage.onnx");
    std::fs::write(&garbage, random_bytes(4096)).unwrap();
    let (ok, text) = serve_until_exit(
        &["--db", db, "--model", garbage.to_str().unwrap()],
        &[],
        &f.dir.join("garbage.log"),
    );
    assert!(!ok, "exited with success; log:\n{text}");
    assert!(text.contains("is not an ONNX model"), "{text}");
}

#[test]
fn a_token_file_others_can_read_stops_the_start_with_the_fix() {
    let _alone = common::alone();
    use std::os::unix::fs::PermissionsExt;
    let f = fixture();
    let token = f.dir.join("open-token");
    std::fs::write(&token, TOKEN).unwrap();
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o644)).unwrap();
    let env = [("VGLOC_ADMIN_TOKEN_FILE", token.to_str().unwrap())];
    let db = f.db_path.to_str().unwrap();
    let (ok, text) = serve_until_exit(&["--db", db], &env, &f.dir.join("perm.log"));
    assert!(!ok);
    assert!(
        text.contains(&format!("chmod 600 {}", token.display())),
        "{text}"
    );
    // Made private, the same file starts the server and its token is the one in force.
    std::fs::set_permissions(&token, std::fs::Permissions::from_mode(0o600)).unwrap();
    let s = ChildServer::start(&f.db_path, &env, &f.dir.join("perm-ok.log"));
    let auth = bearer();
    // (No form: past the token check the add is refused with 415, and nothing changes.)
    let r = post_with(s.addr, "/v1/images", &[("Authorization", &auth)], b"");
    assert_eq!(r.status, 415, "{}", r.text());
    let r = post_with(s.addr, "/v1/images", &[("Authorization", "Bearer no")], b"");
    assert_eq!(r.status, 401);
}

fn with_id(addr: std::net::SocketAddr, path: &str, id: &str, post: bool) -> Reply {
    if post {
        post_with(
            addr,
            path,
            &[("x-request-id", id), ("Authorization", "Bearer wrong")],
            b"x",
        )
    } else {
        let mut r = agent()
            .get(format!("http://{addr}{path}"))
            .header("x-request-id", id)
            .call()
            .unwrap();
        let headers = r
            .headers()
            .iter()
            .map(|(k, v)| (k.as_str().to_string(), v.to_str().unwrap().to_string()))
            .collect();
        Reply {
            status: r.status().as_u16(),
            content_type: String::new(),
            retry_after: None,
            headers,
            body: r.body_mut().read_to_vec().unwrap(),
        }
    }
}

#[test]
fn every_answer_has_a_request_id_and_the_log_lines_carry_it() {
    let _alone = common::alone();
    let f = fixture();
    let log = f.dir.join("ids.log");
    let env = [("VGLOC_ADMIN_TOKEN", TOKEN)];
    let s = ChildServer::start(&f.db_path, &env, &log);
    // A client's id is kept, on successes and on errors alike.
    for (path, id, post, status) in [
        ("/healthz", "client-id-1", false, 200),
        ("/no/such/route", "client-id-2", false, 404),
        ("/v1/snapshot", "wrong-token-req-3", true, 401),
    ] {
        let r = with_id(s.addr, path, id, post);
        assert_eq!(r.status, status, "{path}");
        assert_eq!(r.header("x-request-id"), Some(id), "{path}");
    }
    // A long or unprintable one is replaced; answers without one get one, all different.
    let long = "x".repeat(65);
    let mut seen = std::collections::HashSet::new();
    for id in [long.as_str(), "has space", ""] {
        let r = with_id(s.addr, "/healthz", id, false);
        let got = r.header("x-request-id").unwrap().to_string();
        assert!(!got.is_empty() && got != id, "{id:?} -> {got:?}");
        assert!(seen.insert(got));
    }
    let r = post(s.addr, "/localize", Some("text/plain"), b"x");
    assert_eq!(r.status, 415);
    assert!(seen.insert(r.header("x-request-id").unwrap().to_string()));
    // The log: the answer line of each request, and the handler's own warning, carry it.
    let mut text = String::new();
    for _ in 0..200 {
        text = std::fs::read_to_string(&log).unwrap();
        if text.contains("wrong-token-req-3") {
            break;
        }
        std::thread::sleep(Duration::from_millis(25));
    }
    let line = |needle: &str| {
        text.lines()
            .filter(|l| l.contains(needle))
            .collect::<Vec<_>>()
    };
    assert!(
        line("client-id-1").iter().any(|l| l.contains("answered")),
        "{text}"
    );
    assert!(
        line("client-id-2").iter().any(|l| l.contains("404")),
        "{text}"
    );
    assert!(
        line("wrong-token-req-3")
            .iter()
            .any(|l| l.contains("wrong token")),
        "{text}"
    );
}
