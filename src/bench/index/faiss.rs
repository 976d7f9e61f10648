//! The FAISS side of `vgloc bench index --compare-faiss` (`bench/faiss_bench.py` in a
//! Python venv), and the geographic positives both engines are scored against.

use super::jobs::{BenchIndexArgs, Job};
use crate::bench::report::{Report, Row};
use crate::index::{npy, SearchParams};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// The FAISS side, run by `--compare-faiss`.
const FAISS_SCRIPT: &str = include_str!("../../../bench/faiss_bench.py");

/// Geographic positives of each query, when `X.csv` files sit next to both `.npy` files.
pub fn geo_positives(
    db: &Path,
    q: &Path,
    nq: usize,
    threshold: f64,
) -> Result<Option<Vec<Vec<usize>>>> {
    let (dc, qc) = (db.with_extension("csv"), q.with_extension("csv"));
    if !(dc.is_file() && qc.is_file()) {
        return Ok(None);
    }
    let (dp, qp) = (
        crate::bench::positions::read_positions(&dc)?,
        crate::bench::positions::read_positions(&qc)?,
    );
    Ok(Some(
        qp.iter()
            .take(nq)
            .map(|&(e, n)| {
                (0..dp.len())
                    .filter(|&i| (dp[i].0 - e).hypot(dp[i].1 - n) <= threshold)
                    .collect()
            })
            .collect(),
    ))
}

/// Runs `jobs` through FAISS on the same files, threads, batches and timing, adding its rows.
pub fn faiss(
    a: &BenchIndexArgs,
    jobs: &[Job],
    threads: usize,
    gt: &[Vec<usize>],
    pos: Option<&[Vec<usize>]>,
    report: &mut Report,
) -> Result<()> {
    let dir = std::env::temp_dir().join(format!("vgloc-bench-faiss-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let script = dir.join("faiss_bench.py");
    std::fs::write(&script, FAISS_SCRIPT)?;
    std::fs::write(dir.join("jobs.json"), serde_json::to_string(jobs)?)?;
    let (python, mut cmd) = command(a, &script, &dir, threads);
    eprintln!(
        "running FAISS with {} ({threads} threads)",
        python.display()
    );
    let status = cmd
        .status()
        .with_context(|| format!("running {}", python.display()))?;
    if !status.success() {
        bail!("the FAISS benchmark failed ({status}); is faiss-cpu installed for {}? (python -m venv .venv-bench && .venv-bench/bin/pip install faiss-cpu numpy)", python.display());
    }
    let out: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("results.json"))?)?;
    report.faiss_version = out["faiss_version"].as_str().map(String::from);
    for job in out["jobs"]
        .as_array()
        .context("FAISS results have no jobs")?
    {
        let spec = job["spec"].as_str().unwrap_or_default();
        if let Some(e) = job["error"].as_str() {
            eprintln!("FAISS could not build {spec}: {e}");
            continue;
        }
        if job["metric"]
            .as_str()
            .is_some_and(|m| m != a.metric.as_str())
        {
            eprintln!(
                "note: FAISS ran {spec} with metric {} (it has no {} version)",
                job["metric"],
                a.metric.as_str()
            );
        }
        for run in job["runs"].as_array().context("FAISS job has no runs")? {
            let row = run_row(a, job, run, &dir, gt, pos)?;
            eprintln!("{}", row.line());
            report.rows.push(row);
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// The Python that runs `script` (`--python`, else the bench venv's, else `python3`) and its
/// command line: the same files, threads, batch and timing as our side.
fn command(
    a: &BenchIndexArgs,
    script: &Path,
    dir: &Path,
    threads: usize,
) -> (PathBuf, std::process::Command) {
    let python = a.python.clone().unwrap_or_else(|| {
        let venv = PathBuf::from(".venv-bench/bin/python");
        if venv.exists() {
            venv
        } else {
            PathBuf::from("python3")
        }
    });
    let mut cmd = std::process::Command::new(&python);
    cmd.arg(script)
        .arg("--database")
        .arg(&a.database)
        .arg("--queries")
        .arg(&a.queries)
        .arg("--out")
        .arg(dir);
    if let Some(r) = a.stream_rows {
        cmd.arg("--stream-rows").arg(r.to_string());
    }
    for (k, v) in [
        ("--threads", threads.to_string()),
        ("--k", a.k.to_string()),
        ("--batch", a.batch.to_string()),
        ("--min-time", a.min_time.to_string()),
        ("--best-of", a.best_of.to_string()),
        ("--metric", a.metric.as_str().to_string()),
        (
            "--max-queries",
            a.max_queries.unwrap_or(usize::MAX).to_string(),
        ),
    ] {
        cmd.arg(k).arg(v);
    }
    (python, cmd)
}

/// The report row of one FAISS run of `job` (its neighbour ids in `dir`), scored against
/// the same exact neighbours `gt` and positives `pos` as ours.
fn run_row(
    a: &BenchIndexArgs,
    job: &serde_json::Value,
    run: &serde_json::Value,
    dir: &Path,
    gt: &[Vec<usize>],
    pos: Option<&[Vec<usize>]>,
) -> Result<Row> {
    let ids = npy::read_i64(&dir.join(run["ids"].as_str().unwrap_or_default()))?;
    let rows: Vec<Vec<i64>> = ids
        .data
        .chunks(ids.cols.max(1))
        .map(|r| r.to_vec())
        .collect();
    let p = SearchParams {
        nprobe: run["nprobe"].as_u64().unwrap_or(0) as usize,
        ef_search: run["ef_search"].as_u64().unwrap_or(0) as usize,
    };
    let secs = run["seconds"].as_f64().unwrap_or(f64::NAN);
    let mem = job["memory_bytes"].as_u64().unwrap_or(0) as usize;
    let mut row = Row::new(
        "faiss",
        job["spec"].as_str().unwrap_or_default(),
        1,
        &p,
        job["build_s"].as_f64().unwrap_or(f64::NAN),
        mem,
        gt.len(),
        secs,
        &rows,
        gt,
        pos,
        a.k,
    );
    row.peak_rss_bytes = run["peak_rss_bytes"].as_u64().map(|b| b as usize);
    Ok(row)
}
