//! The soak client's request mix, the expected answer of each kind, and the RSS sampler.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use vgloc::dataset::GeoTag;

/// What a request is, and so what it must get.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A raw JPEG body to `/localize`: 200.
    Localize,
    /// The same as a multipart field `image`: 200.
    LocalizeMultipart,
    /// Three frames to `/localize-seq`: 200.
    LocalizeSeq,
    /// An authenticated `POST /v1/images` with UTM fields: 201.
    Add,
    /// Random bytes labelled `image/jpeg` (malformed: any 4xx but 429, the same below).
    BadImage,
    /// A JPEG cut in half.
    TruncatedJpeg,
    /// A `text/plain` body.
    WrongType,
    /// `k=0`.
    BadK,
    /// A multipart form without `image`.
    NoImageField,
    /// A `/localize-seq` form without `frame`.
    SeqNoFrames,
    /// A path that does not exist.
    UnknownPath,
    /// `POST /v1/images` without the token.
    AddNoToken,
}

impl Kind {
    /// Every kind, in report order.
    pub const ALL: [Kind; 12] = [
        Kind::Localize,
        Kind::LocalizeMultipart,
        Kind::LocalizeSeq,
        Kind::Add,
        Kind::BadImage,
        Kind::TruncatedJpeg,
        Kind::WrongType,
        Kind::BadK,
        Kind::NoImageField,
        Kind::SeqNoFrames,
        Kind::UnknownPath,
        Kind::AddNoToken,
    ];

    /// Its name in the report.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Localize => "localize",
            Kind::LocalizeMultipart => "localize (multipart)",
            Kind::LocalizeSeq => "localize-seq",
            Kind::Add => "add (token)",
            Kind::BadImage => "bad: not an image",
            Kind::TruncatedJpeg => "bad: truncated jpeg",
            Kind::WrongType => "bad: text/plain",
            Kind::BadK => "bad: k=0",
            Kind::NoImageField => "bad: no image part",
            Kind::SeqNoFrames => "bad: no frame part",
            Kind::UnknownPath => "bad: unknown path",
            Kind::AddNoToken => "bad: add, no token",
        }
    }

    /// The `route` label the server counts it under.
    pub fn route(self) -> &'static str {
        match self {
            Kind::LocalizeSeq | Kind::SeqNoFrames => "/localize-seq",
            Kind::Add | Kind::AddNoToken => "/v1/images",
            Kind::UnknownPath => "unmatched",
            _ => "/localize",
        }
    }

    /// Sent to the sequence database's server.
    pub fn on_seq_server(self) -> bool {
        matches!(self, Kind::LocalizeSeq | Kind::SeqNoFrames)
    }

    /// The status a well-formed request must get (`None`: malformed, any 4xx but 429).
    pub fn expected(self) -> Option<u16> {
        match self {
            Kind::Localize | Kind::LocalizeMultipart | Kind::LocalizeSeq => Some(200),
            Kind::Add => Some(201),
            _ => None,
        }
    }

    /// `status` is what this kind must get.
    pub fn accepts(self, status: u16) -> bool {
        match self.expected() {
            Some(want) => status == want,
            None => (400..500).contains(&status) && status != 429,
        }
    }
}

/// One request's outcome.
pub struct Sample {
    /// What was sent.
    pub kind: Kind,
    /// HTTP status (0: no answer).
    pub status: u16,
    /// Time to the whole answer.
    pub latency: Duration,
    /// The answer's start, kept only when the status is not the expected one.
    pub body: String,
}

impl Sample {
    /// The status is the one its kind must get.
    pub fn as_expected(&self) -> bool {
        self.kind.accepts(self.status)
    }
}

/// The images and token every client draws from.
pub struct Plan {
    images: Vec<(Vec<u8>, GeoTag)>,
    token: Option<String>,
    with_seq: bool,
}

impl Plan {
    /// The `.jpg` images of `dir`, with the geotags of their names.
    pub fn new(dir: &Path, token: Option<String>, with_seq: bool) -> anyhow::Result<Plan> {
        let mut images = Vec::new();
        for p in vgloc::dataset::list_images(dir)? {
            let tag = GeoTag::parse_file_name(&p.to_string_lossy())?;
            images.push((std::fs::read(&p)?, tag));
        }
        anyhow::ensure!(!images.is_empty(), "no images in {}", dir.display());
        Ok(Plan {
            images,
            token,
            with_seq,
        })
    }
}

/// A request ready to send.
pub struct Request {
    /// Its kind.
    pub kind: Kind,
    method: &'static str,
    path: String,
    content_type: String,
    token: Option<String>,
    body: Vec<u8>,
}

const BOUNDARY: &str = "soakboundary";

fn part(name: &str, filename: Option<&str>, data: &[u8]) -> Vec<u8> {
    let file = filename.map_or(String::new(), |f| format!("; filename=\"{f}\""));
    let head =
        format!("--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"{file}\r\n\r\n");
    [head.as_bytes(), data, b"\r\n"].concat()
}

fn form(parts: &[Vec<u8>]) -> Vec<u8> {
    [parts.concat(), format!("--{BOUNDARY}--\r\n").into_bytes()].concat()
}

fn next(rng: &mut u64) -> u64 {
    // xorshift64*: one generator per client, seeded by its number.
    *rng ^= *rng >> 12;
    *rng ^= *rng << 25;
    *rng ^= *rng >> 27;
    rng.wrapping_mul(0x2545_F491_4F6C_DD1D)
}

/// The `i`-th request of client `c`: 35 % raw `/localize`, 10 % multipart, 20 %
/// `/localize-seq` (raw `/localize` without a sequence server), 10 % adds, 25 % malformed.
pub fn request_plan(plan: &Plan, rng: &mut u64, c: usize, i: u64) -> Request {
    let roll = next(rng) % 100;
    let n = plan.images.len();
    let pick = next(rng) as usize % n;
    let (jpeg, tag) = &plan.images[pick];
    let multipart = format!("multipart/form-data; boundary={BOUNDARY}");
    let r = |kind, path: &str, content_type: &str, body: Vec<u8>| Request {
        kind,
        method: "POST",
        path: path.to_string(),
        content_type: content_type.to_string(),
        token: None,
        body,
    };
    match roll {
        0..35 => r(Kind::Localize, "/localize?k=5", "image/jpeg", jpeg.clone()),
        35..45 => r(
            Kind::LocalizeMultipart,
            "/localize?k=5",
            &multipart,
            form(&[part("image", Some("q.jpg"), jpeg)]),
        ),
        45..65 if plan.with_seq => {
            let frames: Vec<Vec<u8>> = (0..3)
                .map(|f| part("frame", None, &plan.images[(pick + f) % n].0))
                .collect();
            r(
                Kind::LocalizeSeq,
                "/localize-seq?k=3",
                &multipart,
                form(&frames),
            )
        }
        45..65 => r(Kind::Localize, "/localize?k=5", "image/jpeg", jpeg.clone()),
        65..75 => {
            let zone = tag.zone.map_or(String::new(), |z| z.to_string());
            let mut fields = vec![
                part("image", Some("add.jpg"), jpeg),
                part("utm_east", None, format!("{}", tag.east + 1.0).as_bytes()),
                part("utm_north", None, format!("{}", tag.north + 1.0).as_bytes()),
                part("name", None, format!("soak-{c}-{i}.jpg").as_bytes()),
            ];
            if !zone.is_empty() {
                fields.push(part("utm_zone", None, zone.as_bytes()));
            }
            let mut req = r(Kind::Add, "/v1/images", &multipart, form(&fields));
            req.token = plan.token.clone();
            req
        }
        75..78 => {
            let junk: Vec<u8> = (0..2048).map(|_| next(rng) as u8).collect();
            r(Kind::BadImage, "/localize", "image/jpeg", junk)
        }
        78..81 => r(
            Kind::TruncatedJpeg,
            "/localize",
            "image/jpeg",
            jpeg[..jpeg.len() / 2].to_vec(),
        ),
        81..84 => r(
            Kind::WrongType,
            "/localize",
            "text/plain",
            b"hello".to_vec(),
        ),
        84..87 => r(Kind::BadK, "/localize?k=0", "image/jpeg", jpeg.clone()),
        87..90 => r(
            Kind::NoImageField,
            "/localize",
            &multipart,
            form(&[part("note", None, b"no image here")]),
        ),
        90..93 if plan.with_seq => r(
            Kind::SeqNoFrames,
            "/localize-seq",
            &multipart,
            form(&[part("image", Some("q.jpg"), jpeg)]),
        ),
        90..96 => Request {
            method: "GET",
            ..r(Kind::UnknownPath, "/no/such/path", "", Vec::new())
        },
        _ => r(
            Kind::AddNoToken,
            "/v1/images",
            &multipart,
            form(&[part("image", Some("@1@2@.jpg"), jpeg)]),
        ),
    }
}

impl Request {
    /// Sends it to the server at `base` and times the whole answer.
    pub fn send(self, agent: &ureq::Agent, base: &str) -> Sample {
        let url = format!("{base}{}", self.path);
        let t = Instant::now();
        let answer = if self.method == "GET" {
            agent.get(&url).call()
        } else {
            let mut b = agent.post(&url);
            if !self.content_type.is_empty() {
                b = b.header("Content-Type", &self.content_type);
            }
            if let Some(tok) = &self.token {
                b = b.header("Authorization", &format!("Bearer {tok}"));
            }
            b.send(self.body.as_slice())
        };
        let (status, text) = match answer {
            Ok(mut r) => (
                r.status().as_u16(),
                r.body_mut().read_to_string().unwrap_or_default(),
            ),
            Err(e) => (0, e.to_string()),
        };
        let latency = t.elapsed();
        let body = if self.kind.accepts(status) {
            String::new()
        } else {
            text.chars().take(300).collect()
        };
        Sample {
            kind: self.kind,
            status,
            latency,
            body,
        }
    }
}

/// One server's resident memory over the run: (seconds, requests done, RSS in KiB).
pub struct RssTrace {
    name: String,
    points: Vec<(f64, u64, u64)>,
}

fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

impl RssTrace {
    /// Start, peak, and the peak of each quarter of the run, in MiB.
    pub fn summary(&self) -> String {
        let mib = |k: u64| k as f64 / 1024.0;
        let Some(&(_, _, first)) = self.points.first() else {
            return format!("RSS {}: no samples", self.name);
        };
        let peak = self.points.iter().map(|p| p.2).max().unwrap_or(0);
        let q = self.points.len().div_ceil(4).max(1);
        let quarters: Vec<String> = self
            .points
            .chunks(q)
            .map(|c| {
                let top = c.iter().map(|p| p.2).max().unwrap_or(0);
                format!("{:.1} (to {} req)", mib(top), c.last().map_or(0, |p| p.1))
            })
            .collect();
        format!(
            "RSS {}: first sample {:.1} MiB, peak {:.1} MiB over {} samples; peak by quarter: {}",
            self.name,
            mib(first),
            mib(peak),
            self.points.len(),
            quarters.join(", ")
        )
    }
}

/// The sampler thread: every second, the RSS of each named pid.
pub struct Rss(std::thread::JoinHandle<Vec<RssTrace>>);

impl Rss {
    /// Samples `pids` every second until `stop`, with the request count `done`.
    pub fn spawn(pids: Vec<(String, u32)>, stop: Arc<AtomicBool>, done: Arc<AtomicU64>) -> Rss {
        Rss(std::thread::spawn(move || {
            let t = Instant::now();
            let mut traces: Vec<RssTrace> = pids
                .iter()
                .map(|(n, _)| RssTrace {
                    name: n.clone(),
                    points: Vec::new(),
                })
                .collect();
            while !stop.load(Ordering::Relaxed) {
                for (trace, (_, pid)) in traces.iter_mut().zip(&pids) {
                    if let Some(kib) = rss_kib(*pid) {
                        let n = done.load(Ordering::Relaxed);
                        trace.points.push((t.elapsed().as_secs_f64(), n, kib));
                    }
                }
                std::thread::sleep(Duration::from_secs(1));
            }
            traces
        }))
    }

    /// The traces, once `stop` is set.
    pub fn join(self) -> Vec<RssTrace> {
        self.0.join().expect("the RSS sampler")
    }
}
