//! The driver without AFL++: replays a corpus, then runs a bounded number of random
//! mutations of it (bit flips, interesting integers, insertions, deletions, splices, long
//! digit strings), with a watchdog for hangs and the [`crate::guard`] memory limit. It has no
//! coverage feedback: it is the short CI pass, AFL++ is the long search.

use crate::guard;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::SeqCst};
use std::time::{Duration, Instant};

/// Largest mutated input, in bytes.
pub const MAX_INPUT: usize = 1 << 20;

/// A small, seeded random generator (SplitMix64): runs are reproducible from `--seed`.
pub struct Rng(u64);

impl Rng {
    /// A generator from `seed`.
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }
    /// The next 64 random bits.
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// A number in `0..n` (`n` > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
}

const INTERESTING: [u64; 12] = [
    0,
    1,
    0x7F,
    0x80,
    0xFF,
    0x7FFF,
    0xFFFF,
    0x7FFF_FFFF,
    0xFFFF_FFFF,
    1 << 32,
    i64::MAX as u64,
    u64::MAX,
];

/// `input` changed by one to eight random edits, some borrowing from `other`.
pub fn mutate(input: &[u8], other: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut b = input.to_vec();
    for _ in 0..1 + rng.below(8) {
        let at = if b.is_empty() { 0 } else { rng.below(b.len()) };
        match rng.below(9) {
            0 if !b.is_empty() => b[at] ^= 1 << rng.below(8),
            1 if !b.is_empty() => b[at] = rng.next() as u8,
            2 => {
                let v = INTERESTING[rng.below(INTERESTING.len())].to_le_bytes();
                let width = [1, 2, 4, 8][rng.below(4)];
                let v = if rng.below(2) == 0 {
                    v[..width].to_vec()
                } else {
                    v[..width].iter().rev().copied().collect()
                };
                let end = (at + width).min(b.len());
                b.splice(at..end, v);
            }
            3 => {
                let n = 1 + rng.below(16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.next() as u8).collect();
                b.splice(at..at, bytes);
            }
            4 if !b.is_empty() => {
                let end = (at + 1 + rng.below(64)).min(b.len());
                b.drain(at..end);
            }
            5 if !b.is_empty() => {
                let end = (at + 1 + rng.below(64)).min(b.len());
                let copy = b[at..end].to_vec();
                let to = rng.below(b.len() + 1);
                b.splice(to..to, copy);
            }
            6 if !other.is_empty() => {
                let from = rng.below(other.len());
                let end = (from + 1 + rng.below(256)).min(other.len());
                let end_here = (at + rng.below(256)).min(b.len());
                b.splice(at..end_here, other[from..end].iter().copied());
            }
            7 => {
                // Numbers in text formats (names, JSON, headers, query strings).
                let s = [
                    "99999999999999999999",
                    "-1",
                    "0",
                    "1e308",
                    "NaN",
                    "4294967296",
                ][rng.below(6)];
                b.splice(at..at, s.bytes());
            }
            _ => b.truncate(at),
        }
    }
    b.truncate(MAX_INPUT);
    b
}

/// Counts of one driver run.
#[derive(Debug, Default)]
pub struct Stats {
    /// Corpus files replayed.
    pub replayed: u64,
    /// Mutated inputs run.
    pub mutated: u64,
    /// Longest single run.
    pub slowest: Duration,
}

/// Runs target `name` on `data` under the watchdog and memory limit of [`Watchdog`].
pub fn run_one(name: &str, data: &[u8], dog: &Watchdog) -> Duration {
    guard::set_current_input(data);
    let t = Instant::now();
    dog.start();
    crate::run(name, data);
    dog.stop();
    guard::clear_current_input();
    t.elapsed()
}

/// Replays `corpus`, then runs mutations until `runs` inputs or `seconds` have passed.
pub fn drive(name: &str, corpus: &[Vec<u8>], runs: u64, seconds: f64, seed: u64) -> Stats {
    let dog = Watchdog::spawn();
    let mut stats = Stats::default();
    for input in corpus {
        stats.slowest = stats.slowest.max(run_one(name, input, &dog));
        stats.replayed += 1;
    }
    let started = Instant::now();
    let mut rng = Rng::new(seed);
    let empty = Vec::new();
    let mut last_report = Instant::now();
    while stats.mutated < runs && started.elapsed().as_secs_f64() < seconds {
        let base = corpus.get(rng.below(corpus.len().max(1))).unwrap_or(&empty);
        let other = corpus.get(rng.below(corpus.len().max(1))).unwrap_or(&empty);
        let input = mutate(base, other, &mut rng);
        stats.slowest = stats.slowest.max(run_one(name, &input, &dog));
        stats.mutated += 1;
        if last_report.elapsed() >= REPORT_EVERY {
            last_report = Instant::now();
            eprintln!(
                "{name}: {} mutations, {:.0} s wall, {:.1} s CPU, no finding so far",
                stats.mutated,
                started.elapsed().as_secs_f64(),
                cpu_seconds().unwrap_or(f64::NAN)
            );
        }
    }
    stats
}

/// How often a long run prints its counts (so that a stopped run still has them).
const REPORT_EVERY: Duration = Duration::from_secs(60);

/// CPU time (user + system) of this process so far, from `/proc/self/stat` (Linux).
pub fn cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name (which may hold spaces) end with ')'.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // utime and stime are fields 14 and 15 of the line, 12 and 13 after the name.
    let ticks: u64 = fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?;
    Some(ticks as f64 / 100.0)
}

/// Aborts the process (saving the input) when one run takes longer than its timeout in CPU
/// time, or than its (much longer) wall-time timeout (a run blocked on something). CPU time,
/// because a long run at `nice -n 19` on a busy machine may wait seconds for a core.
pub struct Watchdog;

static RUN_ID: AtomicU64 = AtomicU64::new(0);
static RUNNING: AtomicBool = AtomicBool::new(false);
static TIMEOUT_MS: AtomicU64 = AtomicU64::new(5_000);
static WALL_TIMEOUT_MS: AtomicU64 = AtomicU64::new(300_000);

/// Sets the per-input timeouts of every [`Watchdog`]: CPU time, and wall time.
pub fn set_timeout(cpu_ms: u64, wall_ms: u64) {
    TIMEOUT_MS.store(cpu_ms, SeqCst);
    WALL_TIMEOUT_MS.store(wall_ms, SeqCst);
}

impl Watchdog {
    /// Starts the watching thread. It reads the process's CPU time every 50 ms (not per
    /// input, which would slow the fast targets), so a hang is seen up to 50 ms late.
    pub fn spawn() -> Self {
        std::thread::spawn(|| {
            let (mut seen, mut cpu0, mut wall0) = (u64::MAX, 0.0, Instant::now());
            loop {
                std::thread::sleep(Duration::from_millis(50));
                let id = RUN_ID.load(SeqCst);
                let cpu = cpu_seconds().unwrap_or(0.0);
                if !RUNNING.load(SeqCst) || id != seen {
                    (seen, cpu0, wall0) = (id, cpu, Instant::now());
                    continue;
                }
                let (limit, wall_limit) = (TIMEOUT_MS.load(SeqCst), WALL_TIMEOUT_MS.load(SeqCst));
                let cpu_ms = ((cpu - cpu0) * 1e3) as u64;
                let wall_ms = wall0.elapsed().as_millis() as u64;
                if cpu_ms > limit || wall_ms > wall_limit {
                    guard::report(&format!(
                        "hang: one input ran for {cpu_ms} ms of CPU time, {wall_ms} ms of wall \
                         time (limits {limit} and {wall_limit} ms)"
                    ));
                }
            }
        });
        Watchdog
    }
    fn start(&self) {
        RUN_ID.fetch_add(1, SeqCst);
        RUNNING.store(true, SeqCst);
    }
    fn stop(&self) {
        RUNNING.store(false, SeqCst);
    }
}
