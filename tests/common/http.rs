//! The HTTP side of the service tests: a client that treats every status as an answer,
//! multipart forms, raw sockets for uploads that stall or lie about their length, and
//! `/metrics` readings.

use super::spec::conforms;
use serde_json::Value;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::sync::OnceLock;
use std::time::Duration;

/// An answer.
pub struct Reply {
    /// HTTP status.
    pub status: u16,
    /// `Content-Type`.
    pub content_type: String,
    /// `Retry-After`, when present.
    pub retry_after: Option<String>,
    /// Every header, names lower-case.
    pub headers: Vec<(String, String)>,
    /// The body.
    pub body: Vec<u8>,
}

impl Reply {
    /// The body as JSON (panics otherwise).
    pub fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }
    /// `error.code` of an error body, or "".
    pub fn code(&self) -> String {
        self.json()["error"]["code"]
            .as_str()
            .unwrap_or("")
            .to_string()
    }
    /// The body as text.
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
    /// The value of header `name` (lower-case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }
}

/// The client of the tests: no proxy, statuses are answers, 120 s budget.
pub fn agent() -> &'static ureq::Agent {
    static A: OnceLock<ureq::Agent> = OnceLock::new();
    A.get_or_init(|| {
        ureq::Agent::new_with_config(
            ureq::Agent::config_builder()
                .http_status_as_error(false)
                .proxy(None)
                .timeout_global(Some(Duration::from_secs(120)))
                .build(),
        )
    })
}

fn reply(r: Result<ureq::http::Response<ureq::Body>, ureq::Error>) -> Reply {
    let mut r = r.expect("HTTP exchange");
    let headers: Vec<(String, String)> = r
        .headers()
        .iter()
        .filter_map(|(k, v)| Some((k.as_str().to_string(), v.to_str().ok()?.to_string())))
        .collect();
    let content_type = headers
        .iter()
        .find(|(k, _)| k == "content-type")
        .map(|(_, v)| v.clone())
        .unwrap_or_default();
    let retry_after = headers
        .iter()
        .find(|(k, _)| k == "retry-after")
        .map(|(_, v)| v.clone());
    Reply {
        status: r.status().as_u16(),
        content_type,
        retry_after,
        headers,
        body: r.body_mut().read_to_vec().unwrap(),
    }
}

/// `GET path`.
pub fn get(addr: SocketAddr, path: &str) -> Reply {
    reply(agent().get(format!("http://{addr}{path}")).call())
}

/// `POST path` with `headers` and `body`.
pub fn post_with(addr: SocketAddr, path: &str, headers: &[(&str, &str)], body: &[u8]) -> Reply {
    let mut req = agent().post(format!("http://{addr}{path}"));
    for (k, v) in headers {
        req = req.header(*k, *v);
    }
    reply(req.send(body))
}

/// `POST path` with an optional `Content-Type`.
pub fn post(addr: SocketAddr, path: &str, content_type: Option<&str>, body: &[u8]) -> Reply {
    let h: Vec<(&str, &str)> = content_type
        .map(|c| ("Content-Type", c))
        .into_iter()
        .collect();
    post_with(addr, path, &h, body)
}

/// One part of a multipart form: a file (with a file name) or a text field.
pub enum Part<'a> {
    /// `name`, file name, bytes.
    File(&'a str, &'a str, &'a [u8]),
    /// `name`, text.
    Text(&'a str, &'a str),
}

/// A `multipart/form-data` body of `parts`: (Content-Type, body).
pub fn form(parts: &[Part]) -> (String, Vec<u8>) {
    let boundary = "vgloc-test-boundary-7d3f";
    let mut body = Vec::new();
    for p in parts {
        match p {
            Part::File(name, file, data) => {
                write!(
                    body,
                    "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{file}\"\r\nContent-Type: application/octet-stream\r\n\r\n"
                )
                .unwrap();
                body.extend_from_slice(data);
            }
            Part::Text(name, text) => {
                write!(
                    body,
                    "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n{text}"
                )
                .unwrap();
            }
        }
        body.extend_from_slice(b"\r\n");
    }
    write!(body, "--{boundary}--\r\n").unwrap();
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// A form of file parts named `fields` (file name `x.jpg`, type `image/jpeg`).
pub fn multipart(fields: &[(&str, &[u8])]) -> (String, Vec<u8>) {
    let boundary = "vgloc-test-boundary-7d3f";
    let mut body = Vec::new();
    for (name, data) in fields {
        write!(
            body,
            "--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"x.jpg\"\r\nContent-Type: image/jpeg\r\n\r\n"
        )
        .unwrap();
        body.extend_from_slice(data);
        body.extend_from_slice(b"\r\n");
    }
    write!(body, "--{boundary}--\r\n").unwrap();
    (format!("multipart/form-data; boundary={boundary}"), body)
}

/// The bytes of a file.
pub fn read(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

/// The value of the first line of `/metrics` that is exactly `series VALUE`.
pub fn metric(addr: SocketAddr, series: &str) -> Option<f64> {
    let r = get(addr, "/metrics");
    r.text().lines().find_map(|l| {
        l.strip_prefix(series)?
            .strip_prefix(' ')?
            .trim()
            .parse()
            .ok()
    })
}

/// Waits (bounded) until `series` reads `value`.
pub fn wait_metric(addr: SocketAddr, series: &str, value: f64) {
    for _ in 0..1000 {
        if metric(addr, series) == Some(value) {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("{series} never reached {value}");
}

/// `/healthz` answers 200, as documented.
pub fn assert_alive(addr: SocketAddr) {
    let r = get(addr, "/healthz");
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("get", Some("/healthz"), &r);
}

/// Sends a request line, headers and the first `sent` bytes of a body, and leaves the
/// connection open.
pub fn open_upload(addr: SocketAddr, content_length: usize, sent: &[u8]) -> TcpStream {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    write!(
        s,
        "POST /localize HTTP/1.1\r\nHost: {addr}\r\nContent-Type: image/jpeg\r\nContent-Length: {content_length}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    s.write_all(sent).unwrap();
    s.flush().unwrap();
    s
}

/// Reads a whole `Connection: close` response. A reset after the response (the server
/// closing with unread request bytes) ends the read like EOF.
pub fn read_response(mut s: TcpStream) -> Reply {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 8192];
    loop {
        match s.read(&mut chunk) {
            Ok(0) => break,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) if e.kind() == std::io::ErrorKind::ConnectionReset && !buf.is_empty() => break,
            Err(e) => panic!("reading the response: {e}"),
        }
    }
    parse_response(buf)
}

/// An answer from its raw bytes (head and whole body).
pub fn parse_response(buf: Vec<u8>) -> Reply {
    let split = buf
        .windows(4)
        .position(|w| w == b"\r\n\r\n")
        .expect("a complete response head");
    let head = String::from_utf8_lossy(&buf[..split]).to_string();
    let mut body = buf[split + 4..].to_vec();
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    let header = |name: &str| {
        head.lines()
            .filter_map(|l| l.split_once(':'))
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.trim().to_string())
    };
    if header("transfer-encoding").is_some_and(|v| v.contains("chunked")) {
        let mut out = Vec::new();
        let mut rest = &body[..];
        loop {
            let nl = rest.windows(2).position(|w| w == b"\r\n").unwrap();
            let n = usize::from_str_radix(std::str::from_utf8(&rest[..nl]).unwrap().trim(), 16)
                .unwrap();
            if n == 0 {
                break;
            }
            out.extend_from_slice(&rest[nl + 2..nl + 2 + n]);
            rest = &rest[nl + 4 + n..];
        }
        body = out;
    }
    let headers = head
        .lines()
        .skip(1)
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    Reply {
        status,
        content_type: header("content-type").unwrap_or_default(),
        retry_after: header("retry-after"),
        headers,
        body,
    }
}

/// A `POST /localize` that must answer 200 (and conform); its JSON.
pub fn localize_ok(addr: SocketAddr, query: &str, ct: &str, body: &[u8]) -> Value {
    let r = post(addr, &format!("/localize{query}"), Some(ct), body);
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("post", Some("/localize"), &r);
    r.json()
}

/// `img` encoded as PNG.
pub fn png(img: &image::RgbImage) -> Vec<u8> {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .unwrap();
    bytes
}

/// `n` pseudo-random bytes (xorshift, fixed seed).
pub fn random_bytes(n: usize) -> Vec<u8> {
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    (0..n)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect()
}

/// The candidate ids of a `/localize` answer, in rank order.
pub fn ids(v: &Value) -> Vec<u64> {
    v["candidates"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["id"].as_u64().unwrap())
        .collect()
}

/// What answers show of an absolute recorded image path: its folder and file name.
pub fn public(p: &Path) -> String {
    assert!(p.is_absolute(), "{} is not absolute", p.display());
    let name = |q: Option<&Path>| {
        q.and_then(|q| q.file_name())
            .unwrap()
            .to_string_lossy()
            .into_owned()
    };
    format!("{}/{}", name(p.parent()), name(Some(p)))
}
