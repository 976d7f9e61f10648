//! The positions in a CSV written by `vgloc export` (beside its `.npy`), which the index and
//! store benchmarks score geographic recall against.

use anyhow::{Context, Result};
use std::path::Path;

/// Reads positions (`utm_east`, `utm_north`) back from a CSV written by `vgloc export`.
pub fn read_positions(path: &Path) -> Result<Vec<(f64, f64)>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let head: Vec<&str> = lines.next().unwrap_or_default().split(',').collect();
    let col = |name: &str| {
        head.iter()
            .position(|h| *h == name)
            .with_context(|| format!("{}: no {name} column", path.display()))
    };
    let (e, n) = (col("utm_east")?, col("utm_north")?);
    lines
        .filter(|l| !l.is_empty())
        .map(|l| {
            // Paths may be quoted and contain commas: count columns from the right.
            let cells: Vec<&str> = l.rsplitn(head.len() - 1, ',').collect();
            let from_right = |c: usize| cells.get(head.len() - 1 - c).copied().unwrap_or("");
            let parse = |c: usize| {
                from_right(c)
                    .parse::<f64>()
                    .with_context(|| format!("{}: bad number in {l:?}", path.display()))
            };
            Ok((parse(e)?, parse(n)?))
        })
        .collect()
}
