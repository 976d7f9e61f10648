//! `vgloc-fuzz`: runs vgloc's fuzz targets (see `fuzz/README.md`).
//!
//! ```text
//! vgloc-fuzz list
//! vgloc-fuzz seeds OUT_DIR [SHARED_CORRIDOR_DIR] [FIXTURES_DIR]
//! vgloc-fuzz replay TARGET PATH...
//! vgloc-fuzz mutate TARGET CORPUS_DIR [--runs N] [--seconds S] [--seed N]
//!                   [--timeout-ms CPU_MS] [--wall-timeout-ms MS] [--memory-mb M] [--findings DIR]
//! vgloc-fuzz afl TARGET          (built with `cargo afl build --features afl`)
//! ```

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use vgloc_fuzz::{guard, mutate, TARGETS};

#[global_allocator]
static ALLOC: guard::Guarded = guard::Guarded;

fn files(path: &Path) -> Result<Vec<PathBuf>> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let mut out: Vec<PathBuf> = std::fs::read_dir(path)
        .with_context(|| format!("reading {}", path.display()))?
        .map(|e| e.map(|e| e.path()))
        .collect::<std::io::Result<_>>()?;
    out.retain(|p| p.is_file());
    out.sort();
    Ok(out)
}

fn check_target(name: &str) -> Result<()> {
    if name != "selftest" && !TARGETS.iter().any(|(t, _)| *t == name) {
        let names: Vec<&str> = TARGETS.iter().map(|(t, _)| *t).collect();
        bail!(
            "unknown target {name:?}; the targets are {}",
            names.join(", ")
        );
    }
    Ok(())
}

fn flag<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> Result<T> {
    match args.iter().position(|a| a == name) {
        None => Ok(default),
        Some(i) => {
            let v = args
                .get(i + 1)
                .with_context(|| format!("{name} needs a value"))?;
            v.parse()
                .ok()
                .with_context(|| format!("{name} {v:?} is not valid"))
        }
    }
}

fn install_panic_hook() {
    std::panic::set_hook(Box::new(|info| {
        guard::report(&format!("crash: {info}"));
    }));
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize| args.get(i).map(String::as_str);
    match (arg(0), arg(1)) {
        (Some("list"), _) => {
            for (name, what) in TARGETS {
                println!("{name:12} {what}");
            }
        }
        (Some("seeds"), Some(out)) => {
            let shared = arg(2).unwrap_or("../shared/data/corridor");
            let fixtures = arg(3).unwrap_or("tests/fixtures/zoo");
            vgloc_fuzz::seeds::write_all(Path::new(out), Path::new(shared), Path::new(fixtures))?;
        }
        (Some("replay"), Some(target)) => {
            check_target(target)?;
            guard::set_memory_limit(guard::DEFAULT_MEMORY_LIMIT);
            install_panic_hook();
            let dog = mutate::Watchdog::spawn();
            let mut n = 0;
            for path in &args[2..] {
                for file in files(Path::new(path))? {
                    let data = std::fs::read(&file)?;
                    eprintln!("{target}: {}", file.display());
                    mutate::run_one(target, &data, &dog);
                    n += 1;
                }
            }
            println!("{target}: replayed {n} inputs, no crash, hang or out-of-memory");
        }
        (Some("mutate"), Some(target)) => {
            check_target(target)?;
            let dir = arg(2).context("mutate needs a corpus folder")?;
            let corpus: Vec<Vec<u8>> = files(Path::new(dir))?
                .iter()
                .map(std::fs::read)
                .collect::<std::io::Result<_>>()?;
            let runs = flag(&args, "--runs", u64::MAX)?;
            let seconds = flag(&args, "--seconds", f64::INFINITY)?;
            let seed = flag(&args, "--seed", 1u64)?;
            let cpu_ms = flag(&args, "--timeout-ms", 5_000u64)?;
            mutate::set_timeout(cpu_ms, flag(&args, "--wall-timeout-ms", 60 * cpu_ms)?);
            let mb = flag(&args, "--memory-mb", guard::DEFAULT_MEMORY_LIMIT >> 20)?;
            guard::set_memory_limit(mb << 20);
            let findings: PathBuf = flag(&args, "--findings", PathBuf::from("fuzz/findings"))?;
            std::fs::create_dir_all(&findings)?;
            guard::set_findings_dir(findings);
            install_panic_hook();
            let t = std::time::Instant::now();
            let s = mutate::drive(target, &corpus, runs, seconds, seed);
            println!(
                "{target}: {} corpus inputs and {} mutations (seed {seed}) in {:.1} s ({:.1} s \
                 CPU), slowest {:.1} ms: no crash, hang or out-of-memory",
                s.replayed,
                s.mutated,
                t.elapsed().as_secs_f64(),
                mutate::cpu_seconds().unwrap_or(f64::NAN),
                s.slowest.as_secs_f64() * 1e3
            );
        }
        (Some("afl"), Some(target)) => {
            check_target(target)?;
            afl_main(target.to_string());
        }
        _ => bail!("usage: vgloc-fuzz list | seeds OUT | replay TARGET PATH... | mutate TARGET CORPUS [flags] | afl TARGET"),
    }
    Ok(())
}

#[cfg(feature = "afl")]
fn afl_main(target: String) {
    guard::set_memory_limit(guard::DEFAULT_MEMORY_LIMIT);
    afl::fuzz!(|data: &[u8]| {
        vgloc_fuzz::run(&target, data);
    });
}

#[cfg(not(feature = "afl"))]
fn afl_main(_target: String) {
    eprintln!("this vgloc-fuzz was built without AFL++: cargo afl build --features afl");
    std::process::exit(2);
}
