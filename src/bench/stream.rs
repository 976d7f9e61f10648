//! Where `bench index` reads its database from: the whole `.npy` in memory, or the file a
//! block of rows at a time (`--stream-rows`), so that 10 M × 256 floats (10.2 GB) are
//! never held twice — once as the array, once inside an index — nor at all by IVF-PQ,
//! whose index is 0.4 GB. Both give the same exact top-k and the same index.

use crate::index::coarse::training_rows;
use crate::index::npy::{self, Array, F32Rows};
use crate::index::{Index, IndexOptions, Metric};
use anyhow::Result;
use std::cell::Cell;
use std::path::Path;
use std::time::Instant;

/// The database of a `bench index` run.
#[derive(Debug)]
pub enum Source {
    /// All rows in memory.
    Ram(Array<f32>),
    /// The file, read `block` rows at a time.
    File {
        /// The open file.
        rows: F32Rows,
        /// Rows per read.
        block: usize,
    },
}

impl Source {
    /// Loads `path`, or opens it for reading `stream_rows` rows at a time.
    pub fn open(path: &Path, stream_rows: Option<usize>) -> Result<Self> {
        Ok(match stream_rows {
            None => Source::Ram(npy::read_f32(path)?),
            Some(block) => Source::File {
                rows: F32Rows::open(path)?,
                block: block.max(1),
            },
        })
    }

    /// Rows and columns.
    pub fn shape(&self) -> (usize, usize) {
        match self {
            Source::Ram(a) => (a.rows, a.cols),
            Source::File { rows, .. } => (rows.rows, rows.cols),
        }
    }

    /// Row ids of the exact top-`k` of each query, best first.
    pub fn exact(&self, q: &[f32], k: usize, metric: Metric) -> Result<Vec<Vec<usize>>> {
        let ids = |l: Vec<crate::index::Neighbor>| l.into_iter().map(|h| h.index).collect();
        let (rows, block) = match self {
            Source::Ram(a) => {
                return Ok(crate::index::search(&a.data, a.cols, q, k, metric)?
                    .into_iter()
                    .map(ids)
                    .collect())
            }
            Source::File { rows, block } => (rows, *block),
        };
        let mut best: Vec<Vec<crate::index::Neighbor>> = vec![Vec::new(); q.len() / rows.cols];
        for start in (0..rows.rows).step_by(block) {
            let x = rows.read(start, block.min(rows.rows - start))?;
            for (b, l) in best
                .iter_mut()
                .zip(crate::index::search(&x, rows.cols, q, k, metric)?)
            {
                b.extend(l.into_iter().map(|mut h| {
                    h.index += start;
                    h
                }));
                // Higher inner product, lower distance; ties by row, for a stable answer.
                b.sort_by(|x, y| {
                    let o = x.score.total_cmp(&y.score);
                    let o = if metric == Metric::L2 { o } else { o.reverse() };
                    o.then(x.index.cmp(&y.index))
                });
                b.truncate(k);
            }
        }
        Ok(best.into_iter().map(ids).collect())
    }

    /// The index `opts` describes over all rows, and its build seconds. From a file, the
    /// seconds spent reading it are left out, as the in-memory array's load is.
    pub fn build(&self, metric: Metric, opts: &IndexOptions) -> Result<(Index, f64)> {
        let t = Instant::now();
        let (rows, block) = match self {
            Source::Ram(a) => {
                let index = Index::build(a.cols, metric, a.data.clone(), opts)?;
                return Ok((index, t.elapsed().as_secs_f64()));
            }
            Source::File { rows, block } => (rows, *block),
        };
        let (n, dim) = (rows.rows, rows.cols);
        let reading = Cell::new(0.0);
        let timed = |f: &dyn Fn() -> Result<Vec<f32>>| {
            let t = Instant::now();
            let v = f();
            reading.set(reading.get() + t.elapsed().as_secs_f64());
            v
        };
        let mut index = Index::train_picked(dim, metric, n, opts, &mut |k, seed| {
            timed(&|| match training_rows(n, k, seed) {
                None => rows.read(0, n),
                Some(pick) => rows.pick(&pick),
            })
        })?;
        for start in (0..n).step_by(block) {
            index.add(&timed(&|| rows.read(start, block.min(n - start)))?)?;
        }
        Ok((index, t.elapsed().as_secs_f64() - reading.get()))
    }
}

/// Resets this process's peak resident set size (Linux; elsewhere a no-op), so that
/// [`peak_rss_bytes`] measures from here.
pub fn reset_peak_rss() {
    let _ = std::fs::write("/proc/self/clear_refs", "5");
}

/// This process's peak resident set size since start or [`reset_peak_rss`] (Linux only).
pub fn peak_rss_bytes() -> Option<usize> {
    status_bytes("VmHWM:")
}

/// This process's resident set size now (Linux only).
pub fn rss_bytes() -> Option<usize> {
    status_bytes("VmRSS:")
}

/// A `kB` field of `/proc/self/status`, in bytes.
fn status_bytes(field: &str) -> Option<usize> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb = s.lines().find_map(|l| l.strip_prefix(field))?;
    Some(
        kb.trim()
            .trim_end_matches("kB")
            .trim()
            .parse::<usize>()
            .ok()?
            * 1024,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::index::SearchParams;
    use crate::rng::Rng;

    #[test]
    fn a_streamed_database_gives_the_exact_top_k_and_index_of_the_loaded_one() {
        // 70 000 rows: more than PQ's 65 536-row training sample and IVF8's 2048, so both
        // samples are picked rows of the file, not the whole of it.
        let (n, dim, nq) = (70_000, 8, 50);
        let mut rng = Rng::new(3);
        let data: Vec<f32> = (0..n * dim).map(|_| rng.normal()).collect();
        let q: Vec<f32> = (0..nq * dim).map(|_| rng.normal()).collect();
        let dir = std::env::temp_dir().join(format!("vgloc-stream-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("db.npy");
        npy::write_f32(&path, &data, n, dim).unwrap();
        let ram = Source::open(&path, None).unwrap();
        let file = Source::open(&path, Some(6_999)).unwrap();
        assert_eq!(file.shape(), (n, dim));
        for metric in [Metric::InnerProduct, Metric::L2] {
            assert_eq!(
                ram.exact(&q, 10, metric).unwrap(),
                file.exact(&q, 10, metric).unwrap()
            );
        }
        let p = SearchParams::default();
        for spec in ["Flat", "IVF8,Flat", "IVF8,PQ4", "PQ4"] {
            let opts = IndexOptions {
                spec: spec.parse().unwrap(),
                shards: 1,
                seed: 5,
            };
            let (a, _) = ram.build(Metric::InnerProduct, &opts).unwrap();
            let (b, _) = file.build(Metric::InnerProduct, &opts).unwrap();
            assert_eq!(a.len(), b.len(), "{spec}");
            assert_eq!(a.memory_bytes(), b.memory_bytes(), "{spec}");
            assert_eq!(
                a.search(&q, 10, &p).unwrap(),
                b.search(&q, 10, &p).unwrap(),
                "{spec}"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn the_peak_resident_set_restarts_at_a_reset() {
        reset_peak_rss();
        let before = peak_rss_bytes().unwrap();
        let big = vec![1u8; 256 << 20];
        std::hint::black_box(&big);
        let with = peak_rss_bytes().unwrap();
        assert!(with >= before + (200 << 20), "{before} → {with}");
        drop(big);
        reset_peak_rss();
        let after = peak_rss_bytes().unwrap();
        assert!(
            after + (200 << 20) <= with,
            "{with} → {after} after the reset"
        );
    }
}
