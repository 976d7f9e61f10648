//! Positives of sequence retrieval: a query frame's positive database frames (within the
//! threshold, or listed by a ground truth), then a query unit's positive database rows.

use super::Truth;
use crate::dataset::{check_same_zone, positives_within, ImageRecord};
use anyhow::{bail, Context, Result};
use std::collections::HashMap;

/// Frame-level positives: for each query frame, the positive database frames (ascending).
pub fn frame_positives(
    db_frames: &[ImageRecord],
    query_frames: &[ImageRecord],
    truth: &Truth,
) -> Result<Vec<Vec<usize>>> {
    match truth {
        Truth::Radius(r) => {
            check_same_zone(db_frames.iter().chain(query_frames))?;
            Ok(positives_within(db_frames, query_frames, *r))
        }
        Truth::Lists(lists) => {
            let mut by_name: HashMap<String, usize> = HashMap::new();
            for (i, f) in db_frames.iter().enumerate() {
                let name = crate::sequence::vprbench::file_name(&f.path);
                if by_name.insert(name.clone(), i).is_some() {
                    bail!("two database frames are named {name}: the ground truth's names are ambiguous");
                }
            }
            query_frames
                .iter()
                .map(|q| {
                    let name = crate::sequence::vprbench::file_name(&q.path);
                    let listed = lists
                        .get(&name)
                        .with_context(|| format!("query {name} is not in the ground truth"))?;
                    // Listed frames the database does not hold (e.g. cut by windowing) are skipped.
                    let mut v: Vec<usize> = listed
                        .iter()
                        .filter_map(|n| by_name.get(n).copied())
                        .collect();
                    v.sort_unstable();
                    v.dedup();
                    Ok(v)
                })
                .collect()
        }
    }
}

/// Unit-level positives: database row `r` is a positive of query unit `u` when a frame of
/// `r` is a positive of a frame of `u`.
pub fn unit_positives(
    frame_pos: &[Vec<usize>],
    query_units: &[Vec<usize>],
    db_rows: &[Vec<usize>],
    db_frames: usize,
) -> Vec<Vec<usize>> {
    let mut rows_of_frame: Vec<Vec<usize>> = vec![Vec::new(); db_frames];
    for (r, frames) in db_rows.iter().enumerate() {
        for &f in frames {
            rows_of_frame[f].push(r);
        }
    }
    query_units
        .iter()
        .map(|unit| {
            let mut v: Vec<usize> = unit
                .iter()
                .flat_map(|&qf| &frame_pos[qf])
                .flat_map(|&df| &rows_of_frame[df])
                .copied()
                .collect();
            v.sort_unstable();
            v.dedup();
            v
        })
        .collect()
}
