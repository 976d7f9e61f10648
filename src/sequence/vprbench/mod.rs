//! The VPR-Bench dataset layout: `ROOT/ref/` (database frames), `ROOT/query/` (query
//! frames), both named by frame number (`0000000.jpg`, not geotags), and
//! `ROOT/ground_truth_new.npy`, a numpy object array of shape (Q, 2) whose rows are
//! `(query_index, [positive ref indices])`, indices into the name-sorted folders.
//!
//! `np.save` writes an object array as the `.npy` header followed by a pickle of the whole
//! array; [`read_ground_truth`] parses both with a small pickle machine that knows the opcodes
//! numpy and Python lists/ints use (protocols 2–4), without Python.

mod npy;
mod pickle;

pub use npy::{parse_ground_truth, read_ground_truth};

use crate::dataset::{list_images, GeoTag, ImageRecord};
use anyhow::{ensure, Result};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The ground-truth file name of the layout.
pub const GROUND_TRUTH: &str = "ground_truth_new.npy";

/// A VPR-Bench dataset: frames in name order and the positive lists of the ground truth.
#[derive(Debug, Clone)]
pub struct VprBench {
    /// `ref/` images, name-sorted; their tags are placeholders (position 0, 0).
    pub refs: Vec<ImageRecord>,
    /// `query/` images, name-sorted, placeholder tags.
    pub queries: Vec<ImageRecord>,
    /// For each query index, the ascending positive ref indices.
    pub positives: Vec<Vec<usize>>,
}

/// Whether `dir` has the VPR-Bench layout (`ref/`, `query/` and the ground truth).
pub fn is_vprbench(dir: &Path) -> bool {
    dir.join("ref").is_dir() && dir.join("query").is_dir() && dir.join(GROUND_TRUTH).is_file()
}

/// Records with a placeholder position for frames whose names are not geotags.
fn placeholder_records(dir: &Path) -> Result<Vec<ImageRecord>> {
    let paths = list_images(dir)?;
    ensure!(!paths.is_empty(), "no images in {}", dir.display());
    Ok(paths
        .into_iter()
        .map(|path| ImageRecord {
            path,
            tag: GeoTag {
                east: 0.0,
                north: 0.0,
                zone: None,
                lat: None,
                lon: None,
                extra: Vec::new(),
            },
        })
        .collect())
}

impl VprBench {
    /// Reads `ROOT/ref`, `ROOT/query` and `ROOT/ground_truth_new.npy`, checking that every
    /// index of the ground truth names an existing image.
    pub fn load(root: &Path) -> Result<VprBench> {
        ensure!(
            is_vprbench(root),
            "{} is not a VPR-Bench dataset (expected ref/, query/ and {GROUND_TRUTH})",
            root.display()
        );
        let refs = placeholder_records(&root.join("ref"))?;
        let queries = placeholder_records(&root.join("query"))?;
        let gt_path = root.join(GROUND_TRUTH);
        let rows = read_ground_truth(&gt_path)?;
        let mut positives = vec![Vec::new(); queries.len()];
        for (q, refs_of_q) in rows {
            ensure!(
                q < queries.len(),
                "{}: query index {q} but query/ has {} images",
                gt_path.display(),
                queries.len()
            );
            for &r in &refs_of_q {
                ensure!(
                    r < refs.len(),
                    "{}: query {q} lists ref {r} but ref/ has {} images",
                    gt_path.display(),
                    refs.len()
                );
            }
            positives[q].extend(refs_of_q);
        }
        for p in &mut positives {
            p.sort_unstable();
            p.dedup();
        }
        Ok(VprBench {
            refs,
            queries,
            positives,
        })
    }

    /// The ground truth keyed by file name: query file name → positive ref file names.
    pub fn by_name(&self) -> BTreeMap<String, Vec<String>> {
        self.queries
            .iter()
            .zip(&self.positives)
            .map(|(q, pos)| {
                (
                    file_name(&q.path),
                    pos.iter().map(|&r| file_name(&self.refs[r].path)).collect(),
                )
            })
            .collect()
    }
}

/// The file name of `p` as a string (empty if none).
pub(crate) fn file_name(p: &Path) -> String {
    p.file_name()
        .and_then(|n| n.to_str())
        .unwrap_or_default()
        .to_string()
}

/// The `query/` and `ref/` folders of a VPR-Bench root, for messages.
pub fn folders(root: &Path) -> (PathBuf, PathBuf) {
    (root.join("query"), root.join("ref"))
}

#[cfg(test)]
mod tests;
