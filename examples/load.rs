//! Load bench of `vgloc serve` (a bench, not a test): N concurrent clients each send M
//! `POST /localize` requests with images from a folder, then report throughput, latency
//! percentiles, errors by status, and the server-side stage times from `timings_ms`.
//!
//! ```text
//! cargo run --release --example load -- --url http://127.0.0.1:8080 \
//!     --images runs/demo/city/images/test/queries --clients 4 --requests 50
//! ```

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

struct Args {
    url: String,
    images: PathBuf,
    clients: usize,
    requests: usize,
    k: usize,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        url: "http://127.0.0.1:8080".into(),
        images: PathBuf::new(),
        clients: 4,
        requests: 50,
        k: 10,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--url" => a.url = value()?,
            "--images" => a.images = value()?.into(),
            "--clients" => a.clients = value()?.parse().map_err(|e| format!("--clients: {e}"))?,
            "--requests" => {
                a.requests = value()?.parse().map_err(|e| format!("--requests: {e}"))?
            }
            "--k" => a.k = value()?.parse().map_err(|e| format!("--k: {e}"))?,
            other => return Err(format!("unknown flag {other}")),
        }
    }
    if a.images.as_os_str().is_empty() {
        return Err("--images DIR is required (a folder of .jpg/.png/.webp)".into());
    }
    Ok(a)
}

/// One request's outcome.
struct Sample {
    status: u16,
    latency: Duration,
    stages: Option<[f64; 4]>,
}

fn content_type(p: &std::path::Path) -> &'static str {
    match p
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .as_deref()
    {
        Some("png") => "image/png",
        Some("webp") => "image/webp",
        _ => "image/jpeg",
    }
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

fn main() {
    let a = parse_args().unwrap_or_else(|e| {
        eprintln!("error: {e}");
        std::process::exit(2)
    });
    let images: Vec<(Vec<u8>, &'static str)> = vgloc::dataset::list_images(&a.images)
        .expect("listing images")
        .iter()
        .map(|p| (std::fs::read(p).expect("reading image"), content_type(p)))
        .collect();
    assert!(!images.is_empty(), "no images in {}", a.images.display());
    let images = std::sync::Arc::new(images);
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .proxy(None)
        .timeout_global(Some(Duration::from_secs(120)))
        .build()
        .into();
    let url = format!("{}/localize?k={}", a.url.trim_end_matches('/'), a.k);
    let started = Instant::now();
    let workers: Vec<_> = (0..a.clients)
        .map(|c| {
            let (agent, url, images, n) = (agent.clone(), url.clone(), images.clone(), a.requests);
            std::thread::spawn(move || {
                (0..n)
                    .map(|i| {
                        let (body, ct) = &images[(c * n + i) % images.len()];
                        let t = Instant::now();
                        let r = agent
                            .post(&url)
                            .header("Content-Type", *ct)
                            .send(body.as_slice());
                        let (status, stages) = match r {
                            Ok(mut r) => {
                                let status = r.status().as_u16();
                                let v: Option<serde_json::Value> = r
                                    .body_mut()
                                    .read_to_vec()
                                    .ok()
                                    .and_then(|b| serde_json::from_slice(&b).ok());
                                let stages = v.filter(|_| status == 200).map(|v| {
                                    let t = &v["timings_ms"];
                                    ["decode", "extract", "match", "total"]
                                        .map(|k| t[k].as_f64().unwrap_or(f64::NAN))
                                });
                                (status, stages)
                            }
                            Err(_) => (0, None),
                        };
                        Sample {
                            status,
                            latency: t.elapsed(),
                            stages,
                        }
                    })
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    let samples: Vec<Sample> = workers
        .into_iter()
        .flat_map(|w| w.join().unwrap())
        .collect();
    let wall = started.elapsed().as_secs_f64();
    let mut by_status: BTreeMap<u16, usize> = BTreeMap::new();
    for s in &samples {
        *by_status.entry(s.status).or_default() += 1;
    }
    let mut ok: Vec<Duration> = samples
        .iter()
        .filter(|s| s.status == 200)
        .map(|s| s.latency)
        .collect();
    ok.sort();
    let stages: Vec<[f64; 4]> = samples.iter().filter_map(|s| s.stages).collect();
    let mean = |i: usize| stages.iter().map(|s| s[i]).sum::<f64>() / stages.len().max(1) as f64;
    let errors = samples.len() - ok.len();
    println!(
        "clients {} × requests {} = {} in {wall:.2} s",
        a.clients,
        a.requests,
        samples.len()
    );
    println!(
        "throughput   {:.1} req/s (successful)",
        ok.len() as f64 / wall
    );
    println!(
        "latency ms   p50 {:.1}  p99 {:.1}  max {:.1}",
        percentile(&ok, 0.50),
        percentile(&ok, 0.99),
        percentile(&ok, 1.0)
    );
    println!("errors       {errors} (status counts {by_status:?}; 0 = connection error)");
    println!(
        "server ms    decode {:.2}  extract {:.2}  match {:.2}  total {:.2} (means of timings_ms; with 1 client, the single-request cost)",
        mean(0),
        mean(1),
        mean(2),
        mean(3)
    );
}
