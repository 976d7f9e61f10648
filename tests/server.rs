//! The retrieval service, tested through real HTTP on 127.0.0.1: servers started in-process
//! (`vgloc::server::Server`, one per configuration) and, for SIGTERM, the real binary. The
//! database is built once from a small synthetic city and the tiny random-weights model.
//! Every answer is checked against `openapi.yaml` (documented status, required fields).

use serde_json::Value;
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::sync::OnceLock;
use std::time::Duration;
use vgloc::aggregate::{AggregatorKind, AggregatorSpec};
use vgloc::dataset::{load_images, LoadOptions, Role};
use vgloc::index::{Database, Metric};
use vgloc::model::zoo::{build_to, Arch, BuildOptions as ModelOptions};
use vgloc::model::ModelCard;
use vgloc::query::build::{build_database, BuildOptions};
use vgloc::query::extract::ExtractOptions;
use vgloc::server::{Server, ServerConfig};
use vgloc::synth::{generate, SynthConfig};

/// Body limit of the test servers: small, so that "oversize" is cheap to send.
const MAX_BODY: usize = 256 * 1024;

struct Fixture {
    db_path: PathBuf,
    db: Database,
    db_images: Vec<PathBuf>,
    queries: Vec<PathBuf>,
    dir: PathBuf,
    model: PathBuf,
    card: ModelCard,
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        // Statics are never dropped, so each run removes what finished runs left behind.
        let tmp = std::env::temp_dir();
        for e in std::fs::read_dir(&tmp).into_iter().flatten().flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = name.strip_prefix("vgloc-server-") {
                if !std::path::Path::new(&format!("/proc/{pid}")).exists() {
                    let _ = std::fs::remove_dir_all(e.path());
                }
            }
        }
        let dir = tmp.join(format!("vgloc-server-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let city = dir.join("city");
        let synth = SynthConfig {
            places: 30,
            height: 96,
            width: 128,
            seed: 3,
            ..Default::default()
        };
        generate(&synth, &city, true).unwrap();
        let model = build_to(Arch::Tiny, &ModelOptions::default(), &dir.join("models")).unwrap();
        let mut card = ModelCard::load_for(&model).unwrap().unwrap();
        (card.preprocess.height, card.preprocess.width) = (96, 128);
        let records = load_images(&city, Role::Database, &LoadOptions::default()).unwrap();
        let db_images = records.iter().map(|r| r.path.clone()).collect();
        let opts = BuildOptions {
            aggregator: AggregatorSpec {
                kind: AggregatorKind::Gem,
                ..Default::default()
            },
            pca_dim: None,
            metric: Metric::InnerProduct,
            extract: ExtractOptions::default(),
        };
        let db = build_database(&model, card.clone(), records, &opts).unwrap();
        let db_path = dir.join("city.vgdb");
        db.save(&db_path).unwrap();
        let queries = load_images(&city, Role::Queries, &LoadOptions::default())
            .unwrap()
            .into_iter()
            .map(|r| r.path)
            .collect();
        Fixture {
            db_path,
            db,
            db_images,
            queries,
            dir,
            model,
            card,
        }
    })
}

fn test_config() -> ServerConfig {
    let mut cfg = ServerConfig {
        bind: "127.0.0.1:0".into(),
        db: Some(fixture().db_path.clone()),
        ..Default::default()
    };
    cfg.limits.max_body_bytes = MAX_BODY;
    cfg.limits.max_concurrent = 2;
    cfg
}

/// Starts an in-process server with `cfg` on its own runtime thread; returns once ready.
fn start(cfg: ServerConfig) -> SocketAddr {
    let server = Server::bind(cfg).unwrap();
    let addr = server.local_addr();
    std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(server.run(std::future::pending())).unwrap();
    });
    wait_ready(addr);
    addr
}

fn wait_ready(addr: SocketAddr) {
    for _ in 0..600 {
        if get(addr, "/readyz").status == 200 {
            return;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("server at {addr} never became ready");
}

/// The server most tests share (default limits but a small body limit).
fn main_server() -> SocketAddr {
    static S: OnceLock<SocketAddr> = OnceLock::new();
    *S.get_or_init(|| start(test_config()))
}

// ---------------------------------------------------------------- HTTP client and spec check

struct Reply {
    status: u16,
    content_type: String,
    retry_after: Option<String>,
    body: Vec<u8>,
}

impl Reply {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.body)))
    }
    fn code(&self) -> String {
        self.json()["error"]["code"]
            .as_str()
            .unwrap_or("")
            .to_string()
    }
    fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

fn agent() -> &'static ureq::Agent {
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
    let h = |name: &str| {
        r.headers()
            .get(name)
            .and_then(|v| v.to_str().ok())
            .map(str::to_string)
    };
    let content_type = h("content-type").unwrap_or_default();
    let retry_after = h("retry-after");
    Reply {
        status: r.status().as_u16(),
        content_type,
        retry_after,
        body: r.body_mut().read_to_vec().unwrap(),
    }
}

fn get(addr: SocketAddr, path: &str) -> Reply {
    reply(agent().get(format!("http://{addr}{path}")).call())
}

fn post(addr: SocketAddr, path: &str, content_type: Option<&str>, body: &[u8]) -> Reply {
    let mut req = agent().post(format!("http://{addr}{path}"));
    if let Some(ct) = content_type {
        req = req.header("Content-Type", ct);
    }
    reply(req.send(body))
}

fn multipart(fields: &[(&str, &[u8])]) -> (String, Vec<u8>) {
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

fn spec() -> &'static Value {
    static S: OnceLock<Value> = OnceLock::new();
    S.get_or_init(|| {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi.yaml")).unwrap();
        serde_norway::from_str(&text).expect("openapi.yaml parses")
    })
}

fn resolve(v: &Value) -> &Value {
    match v.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let ptr = r.strip_prefix('#').expect("local $ref");
            resolve(
                spec()
                    .pointer(ptr)
                    .unwrap_or_else(|| panic!("dangling $ref {r}")),
            )
        }
        None => v,
    }
}

/// Checks `value` against the subset of JSON Schema the spec uses: type (or list of types),
/// required, properties, additionalProperties: false, items, enum, oneOf.
fn validate(value: &Value, schema: &Value, at: &str) -> Result<(), String> {
    let schema = resolve(schema);
    if let Some(alts) = schema.get("oneOf").and_then(Value::as_array) {
        let errs: Vec<String> = alts
            .iter()
            .filter_map(|a| validate(value, a, at).err())
            .collect();
        if errs.len() == alts.len() {
            return Err(format!("{at}: matches no alternative: {errs:?}"));
        }
    }
    if let Some(t) = schema.get("type") {
        let types: Vec<&str> = match t {
            Value::String(s) => vec![s.as_str()],
            Value::Array(a) => a.iter().filter_map(Value::as_str).collect(),
            _ => return Err(format!("bad type in schema at {at}")),
        };
        let ok = types.iter().any(|t| match *t {
            "object" => value.is_object(),
            "array" => value.is_array(),
            "string" => value.is_string(),
            "integer" => value.is_i64() || value.is_u64(),
            "number" => value.is_number(),
            "boolean" => value.is_boolean(),
            "null" => value.is_null(),
            _ => false,
        });
        if !ok {
            return Err(format!("{at}: {value} is not of type {types:?}"));
        }
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array) {
        if !e.contains(value) {
            return Err(format!("{at}: {value} not in {e:?}"));
        }
    }
    if let Some(obj) = value.as_object() {
        let required = schema.get("required").and_then(Value::as_array);
        for key in required.into_iter().flatten().filter_map(Value::as_str) {
            if !obj.contains_key(key) {
                return Err(format!("{at}: required field {key} missing in {value}"));
            }
        }
        let props = schema.get("properties").and_then(Value::as_object);
        for (k, v) in obj {
            match props.and_then(|p| p.get(k)) {
                Some(s) => validate(v, s, &format!("{at}.{k}"))?,
                None if schema.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    return Err(format!("{at}: field {k} is not documented"))
                }
                None => {}
            }
        }
    }
    if let (Some(items), Some(arr)) = (schema.get("items"), value.as_array()) {
        for (i, v) in arr.iter().enumerate() {
            validate(v, items, &format!("{at}[{i}]"))?;
        }
    }
    Ok(())
}

/// Asserts that the spec documents this reply: the status for the route and method (or the
/// shared NotFound / MethodNotAllowed responses), its media type, and the body's schema.
fn conforms(method: &str, route: Option<&str>, r: &Reply) {
    let s = spec();
    let op = route.map(|p| &s["paths"][p][method]);
    let documented = match op {
        Some(op) if op.is_object() => op["responses"].get(r.status.to_string()),
        Some(_) => {
            assert_eq!(r.status, 405, "{method} {route:?} is not documented");
            s.pointer("/components/responses/MethodNotAllowed")
        }
        None => {
            assert_eq!(r.status, 404, "unknown routes must answer 404");
            s.pointer("/components/responses/NotFound")
        }
    };
    let resp = resolve(documented.unwrap_or_else(|| {
        panic!(
            "status {} of {method} {route:?} is not in openapi.yaml: {}",
            r.status,
            r.text()
        )
    }));
    let media = r.content_type.split(';').next().unwrap().trim();
    let schema = resp["content"].get(media).unwrap_or_else(|| {
        panic!(
            "{method} {route:?} {}: media type {media:?} not documented",
            r.status
        )
    });
    if media == "application/json" {
        if let Err(e) = validate(&r.json(), &schema["schema"], "$") {
            panic!("{method} {route:?} {}: {e}", r.status);
        }
    }
}

fn assert_alive(addr: SocketAddr) {
    let r = get(addr, "/healthz");
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("get", Some("/healthz"), &r);
}

fn read(p: &PathBuf) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

// ---------------------------------------------------------------- raw sockets

/// Sends a request line, headers and the first `sent` bytes of a body, and leaves the
/// connection open.
fn open_upload(addr: SocketAddr, content_length: usize, sent: &[u8]) -> TcpStream {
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
fn read_response(mut s: TcpStream) -> Reply {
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
    Reply {
        status,
        content_type: header("content-type").unwrap_or_default(),
        retry_after: header("retry-after"),
        body,
    }
}

fn metric(addr: SocketAddr, series: &str) -> Option<f64> {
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
fn wait_metric(addr: SocketAddr, series: &str, value: f64) {
    for _ in 0..1000 {
        if metric(addr, series) == Some(value) {
            return;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    panic!("{series} never reached {value}");
}

// ---------------------------------------------------------------- tests

fn localize_ok(addr: SocketAddr, query: &str, ct: &str, body: &[u8]) -> Value {
    let r = post(addr, &format!("/localize{query}"), Some(ct), body);
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("post", Some("/localize"), &r);
    r.json()
}

#[test]
fn a_database_image_comes_back_at_rank_1() {
    let f = fixture();
    let addr = main_server();
    for i in [0, 7, f.db_images.len() - 1] {
        let path = &f.db_images[i];
        let v = localize_ok(addr, "", "image/jpeg", &read(path));
        let top = &v["candidates"][0];
        assert_eq!(top["rank"], 1);
        assert_eq!(top["id"], i);
        assert_eq!(top["path"], path.display().to_string());
        assert!(top["score"].as_f64().unwrap() > 0.999, "{top}");
        assert_eq!(v["estimate"]["utm_east"], top["utm_east"]);
        // The metadata comes from the file name: @east@north@zone@band@lat@lon@...
        let tag = &f.db.meta.records[i].tag;
        assert_eq!(top["utm_east"].as_f64().unwrap(), tag.east);
        assert_eq!(top["lat"].as_f64(), tag.lat);
        assert_eq!(top["utm_zone"], tag.zone.unwrap().to_string());
    }
    // The same through a multipart form.
    let (ct, body) = multipart(&[("note", b"hello"), ("image", &read(&f.db_images[3]))]);
    let v = localize_ok(addr, "?k=2", &ct, &body);
    assert_eq!(v["candidates"][0]["id"], 3);
    assert_eq!(v["candidates"].as_array().unwrap().len(), 2);
}

#[test]
fn query_images_get_the_library_answer() {
    let f = fixture();
    let addr = main_server();
    let pipeline = vgloc::query::Pipeline::open(f.db.meta.pipeline.clone(), None).unwrap();
    for q in f.queries.iter().take(8) {
        let v = localize_ok(addr, "", "image/jpeg", &read(q));
        let c = v["candidates"].as_array().unwrap();
        assert_eq!(c.len(), 10, "default k");
        let img = vgloc::query::open_image(q, u64::MAX).unwrap();
        let d = pipeline.describe_image(&img).unwrap();
        let expected = &f.db.search(&d, 10).unwrap()[0];
        for (i, (got, want)) in c.iter().zip(expected).enumerate() {
            assert_eq!(got["rank"], i + 1);
            assert_eq!(got["id"], want.index);
            assert!((got["score"].as_f64().unwrap() - want.score as f64).abs() < 1e-5);
            assert!(got["lat"].is_number() && got["lon"].is_number());
        }
        let scores: Vec<f64> = c.iter().map(|x| x["score"].as_f64().unwrap()).collect();
        assert!(scores.windows(2).all(|w| w[0] >= w[1]), "{scores:?}");
        assert_eq!(v["estimate"]["utm_north"], c[0]["utm_north"]);
        let t = &v["timings_ms"];
        let part = |k: &str| t[k].as_f64().unwrap();
        assert!(["decode", "extract", "match"]
            .iter()
            .all(|k| part(k) >= 0.0));
        assert!(part("total") >= part("decode") + part("extract") + part("match"));
    }
    let v = localize_ok(addr, "?k=3", "image/png", &read(&f.queries[0]));
    assert_eq!(v["candidates"].as_array().unwrap().len(), 3);
}

/// A PNG whose header says 100000×100000 pixels, with a valid chunk CRC.
fn huge_png() -> Vec<u8> {
    let mut bytes = Vec::new();
    image::RgbImage::new(1, 1)
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
    bytes[16..20].copy_from_slice(&100_000u32.to_be_bytes());
    bytes[20..24].copy_from_slice(&100_000u32.to_be_bytes());
    let mut c = 0xFFFF_FFFFu32;
    for &b in &bytes[12..29] {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    bytes[29..33].copy_from_slice(&(!c).to_be_bytes());
    bytes
}

fn random_bytes(n: usize) -> Vec<u8> {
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

/// name, query string, Content-Type, body, expected status, expected code.
type BadCase<'a> = (&'a str, &'a str, Option<&'a str>, Vec<u8>, u16, &'a str);

#[test]
fn bad_input_gets_the_documented_error_and_the_server_keeps_answering() {
    let f = fixture();
    let addr = main_server();
    let jpeg = read(&f.db_images[0]);
    let (mp_ct, mp_no_image) = multipart(&[("photo", &jpeg)]);
    let cases: Vec<BadCase> = vec![
        (
            "empty body",
            "",
            Some("image/jpeg"),
            vec![],
            400,
            "empty_body",
        ),
        (
            "random bytes",
            "",
            Some("image/jpeg"),
            random_bytes(4096),
            415,
            "unsupported_image_format",
        ),
        (
            "truncated JPEG",
            "",
            Some("image/jpeg"),
            jpeg[..jpeg.len() / 2].to_vec(),
            422,
            "corrupt_image",
        ),
        (
            "huge PNG header",
            "",
            Some("image/png"),
            huge_png(),
            413,
            "image_too_large",
        ),
        (
            "wrong content type",
            "",
            Some("text/plain"),
            jpeg.clone(),
            415,
            "unsupported_media_type",
        ),
        (
            "no content type",
            "",
            None,
            jpeg.clone(),
            415,
            "unsupported_media_type",
        ),
        (
            "k=0",
            "?k=0",
            Some("image/jpeg"),
            jpeg.clone(),
            400,
            "invalid_parameter",
        ),
        (
            "k=100000",
            "?k=100000",
            Some("image/jpeg"),
            jpeg.clone(),
            400,
            "invalid_parameter",
        ),
        (
            "k=abc",
            "?k=abc",
            Some("image/jpeg"),
            jpeg.clone(),
            400,
            "invalid_parameter",
        ),
        (
            "unknown parameter",
            "?top=3",
            Some("image/jpeg"),
            jpeg.clone(),
            400,
            "unknown_parameter",
        ),
        (
            "multipart without image",
            "",
            Some(&mp_ct),
            mp_no_image,
            400,
            "missing_image",
        ),
        (
            "multipart without boundary",
            "",
            Some("multipart/form-data"),
            jpeg.clone(),
            400,
            "bad_multipart",
        ),
        (
            "garbage multipart",
            "",
            Some(&mp_ct),
            b"--nope\r\n\r\n".to_vec(),
            400,
            "bad_multipart",
        ),
    ];
    for (name, query, ct, body, status, code) in cases {
        let r = post(addr, &format!("/localize{query}"), ct, &body);
        assert_eq!(
            (r.status, r.code().as_str()),
            (status, code),
            "{name}: {}",
            r.text()
        );
        assert!(!r.json()["error"]["message"].as_str().unwrap().is_empty());
        conforms("post", Some("/localize"), &r);
        assert_alive(addr);
    }
    let r = post(addr, "/localize?k=100000", Some("image/jpeg"), &jpeg);
    assert!(r.text().contains("maximum k of 100"), "{}", r.text());
    for (method, path) in [
        ("get", "/nope"),
        ("post", "/v2/localize"),
        ("get", "/localize/x"),
    ] {
        let r = if method == "get" {
            get(addr, path)
        } else {
            post(addr, path, Some("image/jpeg"), &jpeg)
        };
        assert_eq!((r.status, r.code().as_str()), (404, "not_found"), "{path}");
        conforms(method, None, &r);
        assert_alive(addr);
    }
    let r = get(addr, "/localize");
    assert_eq!((r.status, r.code().as_str()), (405, "method_not_allowed"));
    conforms("get", Some("/localize"), &r);
    let r = post(addr, "/healthz", Some("image/jpeg"), &jpeg);
    assert_eq!(r.status, 405);
    conforms("post", Some("/healthz"), &r);
    // Still answering real queries.
    localize_ok(addr, "", "image/jpeg", &jpeg);
}

#[test]
fn oversize_bodies_are_refused_before_or_while_reading() {
    let addr = main_server();
    // A declared length over the limit: refused from the header, nothing sent.
    let r = read_response(open_upload(addr, 1 << 30, b""));
    assert_eq!((r.status, r.code().as_str()), (413, "payload_too_large"));
    conforms("post", Some("/localize"), &r);
    // A chunked body has no declared length: refused once the count passes the limit.
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(120))).unwrap();
    let n = MAX_BODY + 1;
    write!(
        s,
        "POST /localize HTTP/1.1\r\nHost: {addr}\r\nContent-Type: image/jpeg\r\nTransfer-Encoding: chunked\r\nConnection: close\r\n\r\n{n:x}\r\n"
    )
    .unwrap();
    s.write_all(&vec![0xFF; n]).unwrap();
    s.write_all(b"\r\n0\r\n\r\n").unwrap();
    let r = read_response(s);
    assert_eq!((r.status, r.code().as_str()), (413, "payload_too_large"));
    assert_alive(addr);
}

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
fn metrics_have_the_expected_series() {
    let f = fixture();
    let addr = main_server();
    localize_ok(addr, "", "image/jpeg", &read(&f.db_images[4]));
    get(addr, "/no-such-page");
    let r = get(addr, "/metrics");
    assert_eq!(r.status, 200);
    conforms("get", Some("/metrics"), &r);
    let m = r.text();
    let n = f.db.len();
    for s in [
        "vgloc_http_requests_total{method=\"POST\",route=\"/localize\",status=\"200\"}".to_string(),
        "vgloc_http_requests_total{method=\"GET\",route=\"unmatched\",status=\"404\"}".into(),
        "vgloc_stage_duration_seconds_bucket{stage=\"decode\"".into(),
        "vgloc_stage_duration_seconds_count{stage=\"extract\"}".into(),
        "vgloc_stage_duration_seconds_sum{stage=\"match\"}".into(),
        "vgloc_stage_duration_seconds_count{stage=\"total\"}".into(),
        "vgloc_http_requests_in_flight ".into(),
        format!("vgloc_database_images {n}"),
        format!("vgloc_descriptor_dim {}", f.db.meta.dim),
        format!("vgloc_database_memory_bytes {}", f.db.memory_bytes()),
        "vgloc_ready 1".into(),
        "vgloc_model_info{".into(),
    ] {
        assert!(m.contains(&s), "missing {s} in\n{m}");
    }
    let count = metric(addr, "vgloc_stage_duration_seconds_count{stage=\"total\"}").unwrap();
    assert!(count >= 1.0);
    assert!(m.contains("model=\"tiny\""), "{m}");
}

#[test]
fn info_and_probes() {
    let f = fixture();
    let addr = main_server();
    for p in ["/healthz", "/readyz", "/v1/info"] {
        let r = get(addr, p);
        assert_eq!(r.status, 200, "{p}: {}", r.text());
        conforms("get", Some(p), &r);
    }
    let v = get(addr, "/v1/info").json();
    assert_eq!(v["database_images"], f.db.len());
    assert_eq!(v["descriptor_dim"], f.db.meta.dim);
    assert_eq!(v["database_memory_bytes"], f.db.memory_bytes());
    assert_eq!(v["model"], "tiny");
    assert!(v["aggregator"].as_str().unwrap().starts_with("gem"));
    assert!(!v["index_type"].as_str().unwrap().is_empty());
    assert_eq!(v["limits"]["max_body_bytes"], MAX_BODY);
    assert_eq!(get(addr, "/readyz").json()["status"], "ready");
}

#[test]
fn openapi_documents_every_route_and_only_those() {
    let paths = spec()["paths"].as_object().unwrap();
    assert_eq!(spec()["openapi"].as_str().unwrap().get(..3), Some("3.1"));
    for (method, path) in vgloc::server::ROUTES {
        let op = &paths[path][method];
        assert!(op.is_object(), "{method} {path} is not in openapi.yaml");
        assert!(op["responses"].as_object().is_some_and(|r| !r.is_empty()));
    }
    let documented: usize = paths
        .values()
        .map(|p| {
            p.as_object()
                .unwrap()
                .keys()
                .filter(|k| *k != "parameters")
                .count()
        })
        .sum();
    assert_eq!(documented, vgloc::server::ROUTES.len());
    // ROUTES is the router's list: each answers (neither 404 nor 405).
    let addr = main_server();
    for (method, path) in vgloc::server::ROUTES {
        let r = match method {
            "get" => get(addr, path),
            _ => post(addr, path, Some("image/jpeg"), b""),
        };
        assert!(
            ![404, 405].contains(&r.status),
            "{method} {path}: {}",
            r.status
        );
        conforms(method, Some(path), &r);
    }
    for name in ["NotFound", "MethodNotAllowed"] {
        assert!(
            spec()["components"]["responses"][name].is_object(),
            "{name}"
        );
    }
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

// ---------------------------------------------------------------- POST /localize-seq

/// Frames per sequence of the sequence database.
const SEQ_LEN: usize = 3;
/// `limits.max_seq_frames` of the sequence server: small, so "too many" is cheap.
const SEQ_MAX_FRAMES: usize = 5;

/// A `cat` sequence database (GeM per frame, F = 3) over the fixture's city: the
/// aggregator whose descriptor grows with F, so serving it exercises the sequence warm-up
/// and the exact frame count.
fn seq_fixture() -> &'static (PathBuf, vgloc::sequence::SeqDatabase) {
    static S: OnceLock<(PathBuf, vgloc::sequence::SeqDatabase)> = OnceLock::new();
    S.get_or_init(|| build_seq_db(vgloc::sequence::SeqAggregator::Cat))
}

/// A `mean` sequence database (F = 3) over the same city: any number of query frames.
fn mean_fixture() -> &'static (PathBuf, vgloc::sequence::SeqDatabase) {
    static S: OnceLock<(PathBuf, vgloc::sequence::SeqDatabase)> = OnceLock::new();
    S.get_or_init(|| build_seq_db(vgloc::sequence::SeqAggregator::Mean))
}

fn build_seq_db(kind: vgloc::sequence::SeqAggregator) -> (PathBuf, vgloc::sequence::SeqDatabase) {
    {
        use vgloc::sequence::WindowOptions;
        use vgloc::sequence::{build_sequence_database, build_sequences, FrameOrder};
        let f = fixture();
        let frames =
            load_images(&f.dir.join("city"), Role::Database, &LoadOptions::default()).unwrap();
        let window = WindowOptions {
            len: SEQ_LEN,
            stride: 1,
            order: FrameOrder::Field(7),
            group_field: None,
            max_gap_m: Some(40.0),
        };
        let seqs = build_sequences(frames, &window).unwrap();
        let opts = BuildOptions {
            aggregator: AggregatorSpec {
                kind: AggregatorKind::Gem,
                ..Default::default()
            },
            pca_dim: None,
            metric: Metric::InnerProduct,
            extract: ExtractOptions::default(),
        };
        let sdb =
            build_sequence_database(&f.model, f.card.clone(), seqs, kind, &window, &opts).unwrap();
        let path = f.dir.join(format!("city-{kind}{SEQ_LEN}.vgdb"));
        sdb.save(&path).unwrap();
        (path, sdb)
    }
}

fn seq_server() -> SocketAddr {
    static S: OnceLock<SocketAddr> = OnceLock::new();
    *S.get_or_init(|| {
        let mut cfg = test_config();
        cfg.db = Some(seq_fixture().0.clone());
        cfg.limits.max_seq_frames = SEQ_MAX_FRAMES;
        start(cfg)
    })
}

fn frames_form(frames: &[Vec<u8>]) -> (String, Vec<u8>) {
    let fields: Vec<(&str, &[u8])> = frames.iter().map(|b| ("frame", b.as_slice())).collect();
    multipart(&fields)
}

#[test]
fn a_database_sequence_comes_back_at_rank_1() {
    let (_, sdb) = seq_fixture();
    let addr = seq_server();
    let n = sdb.db.len();
    assert!(n > 5, "{n} sequences");
    for i in [0, n / 2, n - 1] {
        let frames = sdb.frames_of(i);
        let bytes: Vec<Vec<u8>> = frames.iter().map(|r| read(&r.path)).collect();
        let (ct, body) = frames_form(&bytes);
        let r = post(addr, "/localize-seq?k=3", Some(&ct), &body);
        assert_eq!(r.status, 200, "{}", r.text());
        conforms("post", Some("/localize-seq"), &r);
        let v = r.json();
        assert_eq!(v["candidates"].as_array().unwrap().len(), 3);
        let top = &v["candidates"][0];
        assert_eq!(
            (top["rank"].as_u64(), top["id"].as_u64()),
            (Some(1), Some(i as u64))
        );
        assert!(top["score"].as_f64().unwrap() > 0.999, "{top}");
        let centre = &sdb.db.meta.records[i];
        assert_eq!(top["centre_path"], centre.path.display().to_string());
        assert_eq!(top["utm_east"].as_f64().unwrap(), centre.tag.east);
        assert_eq!(top["lat"].as_f64(), centre.tag.lat);
        assert_eq!(v["estimate"]["utm_north"], top["utm_north"]);
        let got: Vec<&str> = top["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f["path"].as_str().unwrap())
            .collect();
        let want: Vec<String> = frames
            .iter()
            .map(|r| r.path.display().to_string())
            .collect();
        assert_eq!(got, want);
        assert_eq!(top["frames"][1]["id"], sdb.seq.sequences[i][1]);
    }
    let v = get(addr, "/v1/info");
    conforms("get", Some("/v1/info"), &v);
    let v = v.json();
    assert_eq!(v["sequence"]["aggregator"], "cat");
    assert_eq!(v["sequence"]["frames_per_sequence"], SEQ_LEN);
    assert_eq!(v["descriptor_dim"], sdb.db.meta.dim);
    assert_eq!(v["limits"]["max_seq_frames"], SEQ_MAX_FRAMES);
    let m = get(addr, "/metrics").text();
    assert!(
        m.contains("vgloc_seq_stage_duration_seconds_count{stage=\"extract\"}"),
        "{m}"
    );
    assert!(m.contains("route=\"/localize-seq\",status=\"200\""), "{m}");
}

/// name, query string, Content-Type, body, status, code, words the message must contain.
type SeqBadCase<'a> = (
    &'a str,
    &'a str,
    Option<&'a str>,
    Vec<u8>,
    u16,
    &'a str,
    Vec<&'a str>,
);

#[test]
fn bad_sequences_get_the_documented_error_and_the_server_keeps_answering() {
    let (_, sdb) = seq_fixture();
    let addr = seq_server();
    let good: Vec<Vec<u8>> = sdb.frames_of(1).iter().map(|r| read(&r.path)).collect();
    let jpeg = good[0].clone();
    let mut corrupt = good.clone();
    corrupt[1] = jpeg[..jpeg.len() / 2].to_vec();
    let mut garbage = good.clone();
    garbage[2] = random_bytes(500);
    let (ct_none, no_frames) = multipart(&[("image", &jpeg)]);
    let (ct_many, many) = frames_form(&vec![jpeg.clone(); SEQ_MAX_FRAMES + 2]);
    let (ct_two, two) = frames_form(&good[..2]);
    let (ct_bad, bad) = frames_form(&corrupt);
    let (ct_garb, garb) = frames_form(&garbage);
    let cases: Vec<SeqBadCase> = vec![
        (
            "no frames",
            "",
            Some(&ct_none),
            no_frames,
            400,
            "missing_frames",
            vec!["\"frame\""],
        ),
        (
            "too many frames",
            "",
            Some(&ct_many),
            many,
            400,
            "too_many_frames",
            vec!["at most 5", "got 7"],
        ),
        (
            "wrong count for cat",
            "",
            Some(&ct_two),
            two,
            400,
            "wrong_frame_count",
            vec!["exactly 3", "got 2"],
        ),
        (
            "corrupt frame",
            "",
            Some(&ct_bad),
            bad,
            422,
            "corrupt_image",
            vec!["frame 2 of 3"],
        ),
        (
            "not an image",
            "",
            Some(&ct_garb),
            garb,
            415,
            "unsupported_image_format",
            vec!["frame 3 of 3"],
        ),
        (
            "raw image body",
            "",
            Some("image/jpeg"),
            jpeg.clone(),
            415,
            "unsupported_media_type",
            vec!["multipart"],
        ),
        (
            "no content type",
            "",
            None,
            jpeg.clone(),
            415,
            "unsupported_media_type",
            vec![],
        ),
        (
            "not multipart",
            "",
            Some(&ct_two),
            b"just some text".to_vec(),
            400,
            "bad_multipart",
            vec![],
        ),
        (
            "k=0",
            "?k=0",
            Some(&ct_none),
            vec![],
            400,
            "invalid_parameter",
            vec![],
        ),
    ];
    for (name, query, ct, body, status, code, words) in cases {
        let r = post(addr, &format!("/localize-seq{query}"), ct, &body);
        assert_eq!(
            (r.status, r.code().as_str()),
            (status, code),
            "{name}: {}",
            r.text()
        );
        let msg = r.json()["error"]["message"].as_str().unwrap().to_string();
        for w in words {
            assert!(msg.contains(w), "{name}: {msg:?} lacks {w:?}");
        }
        conforms("post", Some("/localize-seq"), &r);
        assert_alive(addr);
    }
    // One image against a cat database of 3-frame sequences: refused, pointing to the route.
    let r = post(addr, "/localize", Some("image/jpeg"), &jpeg);
    assert_eq!(
        (r.status, r.code().as_str()),
        (409, "needs_sequence"),
        "{}",
        r.text()
    );
    assert!(r.text().contains("/localize-seq"));
    conforms("post", Some("/localize"), &r);
    // A single-image database has no sequences to match.
    let (ct, body) = frames_form(&good);
    let r = post(main_server(), "/localize-seq", Some(&ct), &body);
    assert_eq!(
        (r.status, r.code().as_str()),
        (409, "not_a_sequence_database"),
        "{}",
        r.text()
    );
    conforms("post", Some("/localize-seq"), &r);
    assert_alive(main_server());
    // Still answering real sequences.
    let r = post(addr, "/localize-seq", Some(&ct), &body);
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(r.json()["candidates"][0]["id"], 1);
}

#[test]
fn a_mean_sequence_database_takes_any_frame_count_mixed_sizes_and_single_images() {
    let (path, sdb) = mean_fixture();
    let mut cfg = test_config();
    cfg.db = Some(path.clone());
    let addr = start(cfg);
    let i = sdb.db.len() / 2;
    let frames = sdb.frames_of(i);
    let bytes: Vec<Vec<u8>> = frames.iter().map(|r| read(&r.path)).collect();
    // Mixed sizes are accepted: each frame is resized to the network input.
    let mut mixed = bytes.clone();
    let small = image::open(&frames[0].path).unwrap().thumbnail(64, 48);
    mixed[0].clear();
    small
        .write_to(
            &mut std::io::Cursor::new(&mut mixed[0]),
            image::ImageFormat::Png,
        )
        .unwrap();
    for (name, sent) in [
        ("F frames", bytes.clone()),
        ("mixed sizes", mixed),
        ("5 frames", {
            let mut v = bytes.clone();
            v.extend(bytes[..2].iter().cloned());
            v
        }),
    ] {
        let (ct, body) = frames_form(&sent);
        let r = post(addr, "/localize-seq", Some(&ct), &body);
        assert_eq!(r.status, 200, "{name}: {}", r.text());
        conforms("post", Some("/localize-seq"), &r);
        if name == "F frames" {
            assert_eq!(r.json()["candidates"][0]["id"], i);
        }
    }
    // One image on a mean sequence database: a one-frame sequence (im2seq) via /localize.
    let r = post(addr, "/localize", Some("image/jpeg"), &bytes[1]);
    assert_eq!(r.status, 200, "{}", r.text());
    conforms("post", Some("/localize"), &r);
    let v = r.json();
    assert!(v["candidates"][0]["id"].as_u64().unwrap() < sdb.db.len() as u64);
    assert_eq!(
        get(addr, "/v1/info").json()["sequence"]["query_frames"],
        "1 or more"
    );
    assert_alive(addr);
}
