//! Soak test of `vgloc serve` (run by `bench/soak.sh`; a bench, not a test): N concurrent
//! clients send, for a fixed time, a mix of `POST /localize` (raw and multipart),
//! `POST /localize-seq`, malformed requests (each with the 4xx it must get) and
//! authenticated `POST /v1/images` adds. A sampler reads the servers' RSS every second. At
//! the end it reports requests, 5xx, latency percentiles, RSS over time, and checks the
//! servers' `/metrics` request counts against its own.
//!
//! ```text
//! cargo run --release --example soak -- --url http://127.0.0.1:8080 --seq-url http://127.0.0.1:8081 \
//!     --images runs/soak/city/images/test/queries --token-file runs/soak/token \
//!     --pid image=1234 --pid seq=1235 --clients 16 --seconds 600
//! ```

mod parts;

use parts::{request_plan, Kind, Plan, Rss, Sample};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

struct Args {
    url: String,
    seq_url: Option<String>,
    images: PathBuf,
    token_file: Option<PathBuf>,
    pids: Vec<(String, u32)>,
    clients: usize,
    seconds: f64,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        url: "http://127.0.0.1:8080".into(),
        seq_url: None,
        images: PathBuf::new(),
        token_file: None,
        pids: Vec::new(),
        clients: 16,
        seconds: 600.0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--url" => a.url = value()?,
            "--seq-url" => a.seq_url = Some(value()?),
            "--images" => a.images = value()?.into(),
            "--token-file" => a.token_file = Some(value()?.into()),
            "--pid" => {
                let v = value()?;
                let (name, pid) = v.split_once('=').ok_or("--pid NAME=PID")?;
                a.pids
                    .push((name.into(), pid.parse().map_err(|e| format!("--pid: {e}"))?));
            }
            "--clients" => a.clients = value()?.parse().map_err(|e| format!("--clients: {e}"))?,
            "--seconds" => a.seconds = value()?.parse().map_err(|e| format!("--seconds: {e}"))?,
            other => return Err(format!("unknown flag {other}")),
        }
    }
    if a.images.as_os_str().is_empty() {
        return Err("--images DIR is required (geotagged @east@north@...@ query images)".into());
    }
    Ok(a)
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

/// `vgloc_http_requests_total` by (route, status), without the `/metrics` scrapes.
fn server_counts(agent: &ureq::Agent, url: &str) -> Result<BTreeMap<(String, u16), u64>, String> {
    let text = agent
        .get(&format!("{url}/metrics"))
        .call()
        .map_err(|e| e.to_string())?
        .body_mut()
        .read_to_string()
        .map_err(|e| e.to_string())?;
    let mut out = BTreeMap::new();
    for line in text.lines() {
        let Some(rest) = line.strip_prefix("vgloc_http_requests_total{") else {
            continue;
        };
        let (labels, value) = rest.split_once("} ").ok_or("bad metrics line")?;
        let label = |k: &str| {
            labels
                .split(',')
                .find_map(|kv| kv.strip_prefix(&format!("{k}=\"")))
                .map(|v| v.trim_end_matches('"').to_string())
        };
        let (Some(route), Some(status)) = (label("route"), label("status")) else {
            continue;
        };
        if route == "/metrics" {
            continue;
        }
        let status: u16 = status.parse().map_err(|_| "bad status label")?;
        *out.entry((route, status)).or_default() += value.trim().parse::<u64>().unwrap_or(0);
    }
    Ok(out)
}

fn metric(agent: &ureq::Agent, url: &str, name: &str) -> Option<f64> {
    let text = agent
        .get(&format!("{url}/metrics"))
        .call()
        .ok()?
        .body_mut()
        .read_to_string()
        .ok()?;
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
}

fn main() {
    let a = parse_args().unwrap_or_else(|e| {
        eprintln!("error: {e}");
        std::process::exit(2)
    });
    let token = a.token_file.as_ref().map(|p| {
        std::fs::read_to_string(p)
            .expect("reading the token file")
            .trim()
            .to_string()
    });
    let plan = Arc::new(Plan::new(&a.images, token, a.seq_url.is_some()).expect("the images"));
    let agent: ureq::Agent = ureq::Agent::config_builder()
        .http_status_as_error(false)
        .proxy(None)
        .timeout_global(Some(Duration::from_secs(60)))
        .build()
        .into();
    let added_before = metric(&agent, &a.url, "vgloc_database_images_added").unwrap_or(0.0);
    let db_bytes_before = metric(&agent, &a.url, "vgloc_database_memory_bytes").unwrap_or(0.0);
    let before: Vec<_> = [Some(&a.url), a.seq_url.as_ref()]
        .into_iter()
        .flatten()
        .map(|u| server_counts(&agent, u).expect("reading /metrics before the run"))
        .collect();

    let stop = Arc::new(AtomicBool::new(false));
    let done = Arc::new(AtomicU64::new(0));
    let rss = Rss::spawn(a.pids.clone(), stop.clone(), done.clone());
    let started = Instant::now();
    let deadline = started + Duration::from_secs_f64(a.seconds);
    let workers: Vec<_> = (0..a.clients)
        .map(|c| {
            let (agent, plan, done) = (agent.clone(), plan.clone(), done.clone());
            let (url, seq_url) = (a.url.clone(), a.seq_url.clone());
            std::thread::spawn(move || {
                let mut samples = Vec::new();
                let mut rng = 0x5eed_0000_u64 + c as u64;
                let mut i = 0u64;
                while Instant::now() < deadline {
                    let req = request_plan(&plan, &mut rng, c, i);
                    let base = if req.kind.on_seq_server() {
                        seq_url.as_deref().unwrap_or(&url)
                    } else {
                        &url
                    };
                    samples.push(req.send(&agent, base));
                    done.fetch_add(1, Ordering::Relaxed);
                    i += 1;
                }
                samples
            })
        })
        .collect();
    let samples: Vec<Sample> = workers
        .into_iter()
        .flat_map(|w| w.join().expect("a client thread"))
        .collect();
    let wall = started.elapsed().as_secs_f64();
    stop.store(true, Ordering::Relaxed);
    let rss = rss.join();
    report(
        &a,
        &agent,
        &samples,
        wall,
        &rss,
        &before,
        (added_before, db_bytes_before),
    );
}

fn report(
    a: &Args,
    agent: &ureq::Agent,
    samples: &[Sample],
    wall: f64,
    rss: &[parts::RssTrace],
    before: &[BTreeMap<(String, u16), u64>],
    (added_before, db_bytes_before): (f64, f64),
) {
    let n5xx = samples.iter().filter(|s| s.status >= 500).count();
    let conn = samples.iter().filter(|s| s.status == 0).count();
    let wrong = samples.iter().filter(|s| !s.as_expected()).count();
    println!(
        "soak: {} clients for {wall:.0} s: {} requests ({:.1}/s), {n5xx} with 5xx, {conn} connection errors, {wrong} not answered as expected",
        a.clients,
        samples.len(),
        samples.len() as f64 / wall
    );
    print_latencies(samples);
    for t in rss {
        println!("{}", t.summary());
    }
    let agree = metrics_agree(a, agent, samples, before);
    let added = metric(agent, &a.url, "vgloc_database_images_added").unwrap_or(0.0) - added_before;
    let created = samples
        .iter()
        .filter(|s| s.kind == Kind::Add && s.status == 201)
        .count();
    println!("images added: server vgloc_database_images_added +{added}, client 201s {created}");
    let db_bytes = metric(agent, &a.url, "vgloc_database_memory_bytes").unwrap_or(0.0);
    println!(
        "image database in memory: {:.2} MiB -> {:.2} MiB (the added images; part of the image server's RSS growth)",
        db_bytes_before / (1 << 20) as f64,
        db_bytes / (1 << 20) as f64
    );
    let ok = n5xx == 0 && conn == 0 && wrong == 0 && agree && added as usize == created;
    println!(
        "soak: {}",
        if ok {
            "PASS (0 5xx, every request answered as expected, /metrics agrees)"
        } else {
            "FAIL"
        }
    );
    if !ok {
        for s in samples.iter().filter(|s| !s.as_expected()).take(10) {
            println!("  unexpected: {} -> {} {}", s.kind.name(), s.status, s.body);
        }
        std::process::exit(1);
    }
}

/// Latency percentiles and statuses per kind of request, and over all of them.
fn print_latencies(samples: &[Sample]) {
    println!(
        "{:<22} {:>8} {:>9} {:>9} {:>9}  statuses",
        "kind", "requests", "p50 ms", "p99 ms", "max ms"
    );
    let mut all: Vec<Duration> = samples.iter().map(|s| s.latency).collect();
    all.sort();
    for kind in Kind::ALL {
        let mine: Vec<&Sample> = samples.iter().filter(|s| s.kind == kind).collect();
        if mine.is_empty() {
            continue;
        }
        let mut lat: Vec<Duration> = mine.iter().map(|s| s.latency).collect();
        lat.sort();
        let mut statuses: BTreeMap<u16, usize> = BTreeMap::new();
        for s in &mine {
            *statuses.entry(s.status).or_default() += 1;
        }
        println!(
            "{:<22} {:>8} {:>9.1} {:>9.1} {:>9.1}  {statuses:?}",
            kind.name(),
            mine.len(),
            percentile(&lat, 0.5),
            percentile(&lat, 0.99),
            percentile(&lat, 1.0)
        );
    }
    println!(
        "{:<22} {:>8} {:>9.1} {:>9.1} {:>9.1}",
        "all",
        samples.len(),
        percentile(&all, 0.5),
        percentile(&all, 0.99),
        percentile(&all, 1.0)
    );
}

/// Prints each server's own request counts during the run (its /metrics, less those
/// before) beside the client's; whether they agree.
fn metrics_agree(
    a: &Args,
    agent: &ureq::Agent,
    samples: &[Sample],
    before: &[BTreeMap<(String, u16), u64>],
) -> bool {
    let urls: Vec<&String> = [Some(&a.url), a.seq_url.as_ref()]
        .into_iter()
        .flatten()
        .collect();
    let mut agree = true;
    for (i, url) in urls.iter().enumerate() {
        let after = server_counts(agent, url).expect("reading /metrics after the run");
        let mut mine: BTreeMap<(String, u16), u64> = BTreeMap::new();
        for s in samples
            .iter()
            .filter(|s| s.kind.on_seq_server() == (i == 1))
        {
            *mine
                .entry((s.kind.route().to_string(), s.status))
                .or_default() += 1;
        }
        let keys: std::collections::BTreeSet<_> = after.keys().chain(mine.keys()).collect();
        let mut rows = Vec::new();
        for key in keys {
            let server =
                after.get(key).copied().unwrap_or(0) - before[i].get(key).copied().unwrap_or(0);
            let client = mine.get(key).copied().unwrap_or(0);
            if server == 0 && client == 0 {
                continue;
            }
            if server != client {
                agree = false;
            }
            rows.push(format!(
                "{} {}: server {server}, client {client}{}",
                key.0,
                key.1,
                if server == client {
                    ""
                } else {
                    "  <-- differs"
                }
            ));
        }
        println!("/metrics of {url} (vgloc_http_requests_total during the run):");
        for r in rows {
            println!("  {r}");
        }
    }
    agree
}
