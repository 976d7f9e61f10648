//! Sequences from ordered frames: order the frames of a folder into routes, then cut each
//! route into centred windows of an odd length F every S frames. A window never crosses a
//! route: routes are the frames' parent folders by default, or the values of a group field
//! of the `@...@` name, or the second column of a CSV list, optionally split further where
//! consecutive frames are more than a given distance apart.

use crate::dataset::ImageRecord;
use anyhow::{bail, ensure, Context, Result};
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Where the frame order comes from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum FrameOrder {
    /// File-name order within each folder (zero-padded frame numbers sort correctly).
    #[default]
    Name,
    /// A 1-based field of the `@...@` file name (field 7 is the first after lat/lon), compared
    /// as numbers when every value parses as one, else as text. The thesis's MSLS code orders
    /// by its own CSV's timestamp; with our names a frame-index field plays that role.
    Field(usize),
    /// An explicit CSV list: one frame per line, `path[,group]` (a header line starting with
    /// `path` is skipped); paths are matched by their end (file name or relative path).
    /// Frames not listed are left out.
    List(PathBuf),
}

/// How to cut frames into sequences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WindowOptions {
    /// Frames per sequence F (odd, ≥ 1).
    pub len: usize,
    /// Frames between the centres of consecutive windows (≥ 1).
    pub stride: usize,
    /// Frame order.
    pub order: FrameOrder,
    /// 1-based field of the `@...@` name holding a route/sequence id (overrides folders and
    /// the CSV group column).
    pub group_field: Option<usize>,
    /// Start a new route where consecutive frames are farther apart than this (metres).
    pub max_gap_m: Option<f64>,
}

impl Default for WindowOptions {
    fn default() -> Self {
        WindowOptions {
            len: 3,
            stride: 1,
            order: FrameOrder::Name,
            group_field: None,
            max_gap_m: None,
        }
    }
}

impl WindowOptions {
    /// Checks F (odd, ≥ 1) and S (≥ 1).
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.len >= 1 && self.len % 2 == 1,
            "sequence length must be odd and ≥ 1 (centred windows), got {}",
            self.len
        );
        ensure!(self.stride >= 1, "sequence stride must be ≥ 1");
        if let Some(g) = self.max_gap_m {
            ensure!(g.is_finite() && g > 0.0, "max gap must be > 0 metres");
        }
        Ok(())
    }

    /// A short description for logs and reports.
    pub fn describe(&self) -> String {
        let order = match &self.order {
            FrameOrder::Name => "file names".to_string(),
            FrameOrder::Field(f) => format!("field {f}"),
            FrameOrder::List(p) => format!("list {}", p.display()),
        };
        let group = match (self.group_field, &self.order) {
            (Some(f), _) => format!("field {f}"),
            (None, FrameOrder::List(_)) => "list column 2 or folder".into(),
            (None, _) => "folder".into(),
        };
        let gap = self
            .max_gap_m
            .map_or(String::new(), |g| format!(", split over {g} m"));
        format!(
            "F={} stride {} · order by {order} · routes by {group}{gap}",
            self.len, self.stride
        )
    }
}

/// Frames cut into sequences.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sequences {
    /// The frames that belong to a route, route after route, each in its order.
    pub frames: Vec<ImageRecord>,
    /// For each frame, its index in the records given to [`build_sequences`].
    pub source: Vec<usize>,
    /// Each sequence: F indices into `frames`, in frame order; the centre is the middle one.
    pub windows: Vec<Vec<usize>>,
    /// Number of routes.
    pub routes: usize,
    /// Routes shorter than F (they give no sequence).
    pub short_routes: usize,
}

impl Sequences {
    /// The centre frame of sequence `i`.
    pub fn centre(&self, i: usize) -> &ImageRecord {
        let w = &self.windows[i];
        &self.frames[w[w.len() / 2]]
    }

    /// Every frame as its own sequence (F = 1, stride 1), in the given order.
    pub fn singletons(records: Vec<ImageRecord>) -> Sequences {
        let n = records.len();
        Sequences {
            frames: records,
            source: (0..n).collect(),
            windows: (0..n).map(|i| vec![i]).collect(),
            routes: 1,
            short_routes: 0,
        }
    }
}

/// A sort key: a number when the whole column parses as numbers, else text.
#[derive(Debug, Clone, PartialEq)]
enum Key {
    Num(f64),
    Text(String),
}

fn compare(a: &Key, b: &Key) -> Ordering {
    match (a, b) {
        (Key::Num(x), Key::Num(y)) => x.total_cmp(y),
        (Key::Text(x), Key::Text(y)) => x.cmp(y),
        (Key::Num(_), Key::Text(_)) => Ordering::Less,
        (Key::Text(_), Key::Num(_)) => Ordering::Greater,
    }
}

fn field_of(r: &ImageRecord, field: usize, what: &str) -> Result<String> {
    ensure!(
        field >= 1,
        "{what} field numbers are 1-based (field 7 is the first after lat/lon)"
    );
    let name = r.path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    // Fields 1..=6 are parsed into the tag; they are read back from the name for ordering.
    let value = if field <= 6 {
        name.split('@').nth(field).map(str::to_string)
    } else {
        r.tag.field(field).map(str::to_string)
    };
    value.filter(|v| !v.is_empty()).with_context(|| {
        format!(
            "{}: {what} field {field} is empty or missing",
            r.path.display()
        )
    })
}

/// Keys for a column, numeric only if every value is a number.
fn keys(values: Vec<String>) -> Vec<Key> {
    let nums: Option<Vec<f64>> = values.iter().map(|v| v.parse::<f64>().ok()).collect();
    match nums {
        Some(n) if n.iter().all(|x| x.is_finite()) => n.into_iter().map(Key::Num).collect(),
        _ => values.into_iter().map(Key::Text).collect(),
    }
}

fn parent(r: &ImageRecord) -> String {
    r.path
        .parent()
        .map(|p| p.display().to_string())
        .unwrap_or_default()
}

/// Reads a CSV frame list: (path, group) per line.
fn read_list(path: &Path) -> Result<Vec<(String, Option<String>)>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') || (i == 0 && line.starts_with("path")) {
            continue;
        }
        let mut cols = line.split(',').map(|c| c.trim().trim_matches('"'));
        let p = cols.next().unwrap_or("").to_string();
        ensure!(!p.is_empty(), "{}:{}: empty path", path.display(), i + 1);
        let g = cols.next().filter(|g| !g.is_empty()).map(str::to_string);
        out.push((p, g));
    }
    ensure!(!out.is_empty(), "{} lists no frames", path.display());
    Ok(out)
}

/// Orders `records` into routes and cuts them into windows as `opts` says.
pub fn build_sequences(records: Vec<ImageRecord>, opts: &WindowOptions) -> Result<Sequences> {
    opts.validate()?;
    ensure!(!records.is_empty(), "no frames to make sequences of");
    let order = match &opts.order {
        FrameOrder::Name | FrameOrder::Field(_) => sorted_order(&records, opts)?,
        FrameOrder::List(path) => listed_order(&records, opts, path)?,
    };
    let routes = routes(order, &records, opts);
    let h = opts.len / 2;
    let mut seq = Sequences {
        frames: Vec::new(),
        source: Vec::new(),
        windows: Vec::new(),
        routes: routes.len(),
        short_routes: 0,
    };
    for route in &routes {
        let base = seq.frames.len();
        seq.source.extend(route);
        seq.frames.extend(route.iter().map(|&i| records[i].clone()));
        if route.len() < opts.len {
            seq.short_routes += 1;
            continue;
        }
        for c in (h..route.len() - h).step_by(opts.stride) {
            seq.windows.push((base + c - h..=base + c + h).collect());
        }
    }
    ensure!(
        !seq.windows.is_empty(),
        "no sequence of {} frames: all {} routes are shorter ({})",
        opts.len,
        seq.routes,
        opts.describe()
    );
    if seq.short_routes > 0 {
        tracing::warn!(
            "{} of {} routes are shorter than {} frames and give no sequence",
            seq.short_routes,
            seq.routes,
            opts.len
        );
    }
    Ok(seq)
}

/// (record index, group) in route order: by group, then by file name or the order field.
fn sorted_order(records: &[ImageRecord], opts: &WindowOptions) -> Result<Vec<(usize, String)>> {
    let groups: Vec<String> = match opts.group_field {
        Some(f) => records
            .iter()
            .map(|r| field_of(r, f, "group"))
            .collect::<Result<_>>()?,
        None => records.iter().map(parent).collect(),
    };
    let ks: Vec<Key> = match &opts.order {
        FrameOrder::Field(f) => keys(
            records
                .iter()
                .map(|r| field_of(r, *f, "order"))
                .collect::<Result<_>>()?,
        ),
        _ => records
            .iter()
            .map(|r| {
                Key::Text(
                    r.path
                        .file_name()
                        .and_then(|n| n.to_str())
                        .unwrap_or("")
                        .to_string(),
                )
            })
            .collect(),
    };
    let mut idx: Vec<usize> = (0..records.len()).collect();
    idx.sort_by(|&a, &b| groups[a].cmp(&groups[b]).then(compare(&ks[a], &ks[b])));
    Ok(idx.into_iter().map(|i| (i, groups[i].clone())).collect())
}

/// (record index, group) in the order of the CSV list at `path`; every listed frame must
/// name exactly one image, once (unlisted images are left out, with a warning).
fn listed_order(
    records: &[ImageRecord],
    opts: &WindowOptions,
    path: &Path,
) -> Result<Vec<(usize, String)>> {
    let list = read_list(path)?;
    let mut by_end: HashMap<String, Vec<usize>> = HashMap::new();
    for (i, r) in records.iter().enumerate() {
        let name = r.path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        by_end.entry(name.to_string()).or_default().push(i);
    }
    let mut seen = vec![false; records.len()];
    let mut out = Vec::with_capacity(list.len());
    for (line, (p, g)) in list.iter().enumerate() {
        let name = Path::new(p)
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("")
            .to_string();
        let candidates: Vec<usize> = by_end
            .get(&name)
            .map(|c| {
                c.iter()
                    .copied()
                    .filter(|&i| records[i].path.ends_with(p))
                    .collect()
            })
            .unwrap_or_default();
        let i = match candidates.as_slice() {
            [i] => *i,
            [] => bail!(
                "{} line {}: frame {p:?} is not among the images",
                path.display(),
                line + 1
            ),
            _ => bail!(
                "{} line {}: {p:?} matches several images; give a longer relative path",
                path.display(),
                line + 1
            ),
        };
        ensure!(
            !seen[i],
            "{} line {}: frame {p:?} is listed twice",
            path.display(),
            line + 1
        );
        seen[i] = true;
        let group = match opts.group_field {
            Some(f) => field_of(&records[i], f, "group")?,
            None => g.clone().unwrap_or_else(|| parent(&records[i])),
        };
        out.push((i, group));
    }
    let left = seen.iter().filter(|s| !**s).count();
    if left > 0 {
        tracing::warn!(
            "{left} images are not in {} and are left out",
            path.display()
        );
    }
    Ok(out)
}

/// Routes: maximal runs of one group in `order`, split where consecutive frames are more
/// than `opts.max_gap_m` apart.
fn routes(
    order: Vec<(usize, String)>,
    records: &[ImageRecord],
    opts: &WindowOptions,
) -> Vec<Vec<usize>> {
    let mut routes: Vec<Vec<usize>> = Vec::new();
    let mut last: Option<(usize, String)> = None;
    for (i, g) in order {
        let new_route = match &last {
            None => true,
            Some((j, lg)) => {
                *lg != g
                    || opts
                        .max_gap_m
                        .is_some_and(|m| records[*j].tag.distance(&records[i].tag) > m)
            }
        };
        if new_route {
            routes.push(Vec::new());
        }
        routes.last_mut().expect("a route").push(i);
        last = Some((i, g));
    }
    routes
}

#[cfg(test)]
mod tests;
