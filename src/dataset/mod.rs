//! Datasets of geotagged images: the `ROOT/images/{train,val,test}/{database,queries}` layout
//! or a bare folder, file names parsed by [`geotag`], positives by distance in [`positives`].

pub mod geotag;
mod geotag_rules;
pub mod positives;
pub mod utm;

pub use geotag::{GeoTag, GeoTagError, UtmZone};
pub use geotag_rules::{
    check_lat_lon, standard_zone, GeoField, GeoRuleError, AGREEMENT_M, PLAIN_LIMIT_M, UTM_LAT,
    ZONED_EAST, ZONED_NORTH,
};
pub use positives::positives_within;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Image file extensions read from dataset folders (lower-case).
pub const IMAGE_EXTENSIONS: [&str; 4] = ["jpg", "jpeg", "png", "webp"];

/// One geotagged image.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ImageRecord {
    /// Path as found on disk.
    pub path: PathBuf,
    /// Position and metadata from the file name.
    pub tag: GeoTag,
}

/// Which half of a split folder to read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// `database/`: the geotagged reference images.
    Database,
    /// `queries/`: the images to localise.
    Queries,
}

impl Role {
    fn folder(self) -> &'static str {
        match self {
            Role::Database => "database",
            Role::Queries => "queries",
        }
    }
}

/// How to read a folder of images.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Split used when a dataset root is given (`train`, `val` or `test`).
    pub split: String,
    /// Skip (with a warning) files whose names are not geotags, instead of failing.
    pub skip_bad_names: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        LoadOptions {
            split: "test".into(),
            skip_bad_names: false,
        }
    }
}

/// Resolves `dir` to the folder that holds the images: a dataset root (`dir/images/SPLIT/ROLE`),
/// a split folder (`dir/ROLE`), or `dir` itself.
pub fn resolve_folder(dir: &Path, role: Role, split: &str) -> Result<PathBuf> {
    if !dir.is_dir() {
        bail!("{} is not a directory", dir.display());
    }
    for candidate in [
        dir.join("images").join(split).join(role.folder()),
        dir.join(role.folder()),
    ] {
        if candidate.is_dir() {
            return Ok(candidate);
        }
    }
    Ok(dir.to_path_buf())
}

/// All image files under `dir`, recursively, sorted by path so that runs are reproducible.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries =
            std::fs::read_dir(&d).with_context(|| format!("reading directory {}", d.display()))?;
        for entry in entries {
            let path = entry?.path();
            if path.is_dir() {
                stack.push(path);
            } else if path
                .extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
            {
                out.push(path);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Reads the geotagged images of `dir` for `role`. A name that is not a geotag is an error
/// naming the file, or a warning and a skip under `skip_bad_names`.
pub fn load_images(dir: &Path, role: Role, opts: &LoadOptions) -> Result<Vec<ImageRecord>> {
    let folder = resolve_folder(dir, role, &opts.split)?;
    let mut records = Vec::new();
    let mut skipped = 0usize;
    for path in list_images(&folder)? {
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default();
        match GeoTag::parse_file_name(name) {
            Ok(tag) => records.push(ImageRecord { path, tag }),
            Err(e) if opts.skip_bad_names => {
                skipped += 1;
                tracing::warn!("skipping {}: {e}", path.display());
            }
            Err(e) => bail!(
                "{}: {e} (use --skip-bad-names to skip such files)",
                path.display()
            ),
        }
    }
    if records.is_empty() {
        bail!(
            "no geotagged images (.jpg/.jpeg/.png/.webp named @east@north@...) in {}{}",
            folder.display(),
            if skipped > 0 {
                format!(" ({skipped} skipped for bad names)")
            } else {
                String::new()
            }
        );
    }
    if skipped > 0 {
        tracing::warn!(
            "skipped {skipped} files of {} whose names are no valid geotag (--skip-bad-names)",
            folder.display()
        );
    }
    tracing::info!("{} images from {}", records.len(), folder.display());
    Ok(records)
}

/// The rows of `rows` (id, record) whose geotag breaks a rule of [`GeoTag::check`]: what a
/// database written before the rules existed may hold.
pub fn bad_rows<'a>(
    rows: impl IntoIterator<Item = (u64, &'a ImageRecord)>,
) -> Vec<(u64, GeoRuleError)> {
    rows.into_iter()
        .filter_map(|(id, r)| r.tag.check().err().map(|e| (id, e)))
        .collect()
}

/// Logs a warning per bad row of `source` (the first 20, then their count), and returns how
/// many there are. Such a database still loads and serves: people depend on it, and
/// `vgloc check` lists its bad rows and writes a copy without them.
pub fn warn_bad_rows<'a>(
    source: &str,
    rows: impl IntoIterator<Item = (u64, &'a ImageRecord)>,
) -> usize {
    const SHOWN: usize = 20;
    let bad = bad_rows(rows);
    for (id, e) in bad.iter().take(SHOWN) {
        tracing::warn!(row = id, field = e.field.name(), value = %e.value, "{source}: row {id} holds an impossible geotag: {e}");
    }
    if !bad.is_empty() {
        tracing::warn!(
            "{source}: {} rows hold geotags no database should hold{}; `vgloc check` lists \
             them and writes a copy without them (--out)",
            bad.len(),
            if bad.len() > SHOWN {
                format!(" ({SHOWN} shown)")
            } else {
                String::new()
            }
        );
    }
    bad.len()
}

/// Refuses to compare images from different UTM zones or hemispheres (distances across
/// zones are meaningless in metres, northings of 33M and 33N have origins 10,000 km
/// apart), or a mix of zoned and zone-less names. A zone without a band letter matches
/// either hemisphere.
pub fn check_same_zone<'a>(
    records: impl IntoIterator<Item = &'a ImageRecord>,
) -> Result<Option<UtmZone>> {
    let describe = |z: Option<UtmZone>| z.map_or("no zone".into(), |z| z.to_string());
    let mut first: Option<&ImageRecord> = None;
    // The first record with a band, for the hemisphere check.
    let mut banded: Option<&ImageRecord> = None;
    for r in records {
        let zone = r.tag.zone;
        let Some(f) = first else {
            first = Some(r);
            banded = zone.and_then(|z| z.band).map(|_| r);
            continue;
        };
        let fz = f.tag.zone;
        if fz.map(|z| z.number) != zone.map(|z| z.number) {
            bail!(
                "images are in different UTM zones ({} is in {}, {} is in {}): distances across zones \
                 are not metres; split the dataset by zone",
                f.path.display(),
                describe(fz),
                r.path.display(),
                describe(zone),
            );
        }
        let north = zone.and_then(|z| z.is_north());
        match (banded, north) {
            (None, Some(_)) => banded = Some(r),
            (Some(b), Some(n)) if b.tag.zone.and_then(|z| z.is_north()) != Some(n) => bail!(
                "images are in different UTM hemispheres ({} is in {}, {} is in {}): northings \
                 of the two hemispheres are 10,000 km apart; split the dataset by hemisphere",
                b.path.display(),
                describe(b.tag.zone),
                r.path.display(),
                describe(zone),
            ),
            _ => {}
        }
    }
    Ok(first.and_then(|r| r.tag.zone))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn touch(dir: &Path, name: &str) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(name), b"x").unwrap();
    }

    #[test]
    fn reads_the_standard_layout_and_bare_folders() {
        let tmp = std::env::temp_dir().join(format!("vgloc-ds-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        let db = tmp.join("images/test/database/sub");
        touch(&db, "@500001@4000002@33@T@@@.jpg");
        touch(
            &tmp.join("images/test/database"),
            "@500003@4000004@33@T@@@.PNG",
        );
        touch(&tmp.join("images/test/database"), "notes.txt");
        touch(
            &tmp.join("images/test/queries"),
            "@500005@4000006@33@T@@@.jpg",
        );
        let opts = LoadOptions::default();
        let recs = load_images(&tmp, Role::Database, &opts).unwrap();
        assert_eq!(recs.len(), 2);
        let q = load_images(&tmp, Role::Queries, &opts).unwrap();
        assert_eq!(q[0].tag.east, 500005.0);
        // A bare folder is read as is.
        let bare = load_images(&tmp.join("images/test/queries"), Role::Database, &opts).unwrap();
        assert_eq!(bare.len(), 1);
        // A bad name fails and names the file, or is skipped on request.
        touch(&tmp.join("images/test/queries"), "holiday.jpg");
        let e = load_images(&tmp, Role::Queries, &opts)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("holiday.jpg") && e.contains("--skip-bad-names"),
            "{e}"
        );
        let skip = LoadOptions {
            skip_bad_names: true,
            ..Default::default()
        };
        assert_eq!(load_images(&tmp, Role::Queries, &skip).unwrap().len(), 1);
        std::fs::remove_dir_all(&tmp).unwrap();
    }

    #[test]
    fn mixing_zones_is_refused() {
        let rec = |name: &str| ImageRecord {
            path: name.into(),
            tag: GeoTag::parse_file_name(name).unwrap(),
        };
        let a = [
            rec("@500001@4000002@33@T@@@.jpg"),
            rec("@500001@4000002@33@U@@@.jpg"),
        ];
        assert_eq!(check_same_zone(&a).unwrap().unwrap().number, 33);
        let b = [
            rec("@500001@4000002@33@T@@@.jpg"),
            rec("@500001@4000002@32@T@@@.jpg"),
        ];
        let e = check_same_zone(&b).unwrap_err().to_string();
        assert!(
            e.contains("different UTM zones") && e.contains("@32@"),
            "{e}"
        );
        let c = [rec("@500001@4000002@33@T@@@.jpg"), rec("@1@2@@@@@.jpg")];
        assert!(check_same_zone(&c).is_err());
        // Same zone number, other hemisphere: 33M is south of the equator, 33N north.
        let d = [
            rec("@500001@4000002@33@@@@.jpg"),
            rec("@500001@4000002@33@M@@@.jpg"),
            rec("@500001@4000002@33@N@@@.jpg"),
        ];
        let e = check_same_zone(&d).unwrap_err().to_string();
        assert!(e.contains("hemispheres") && e.contains("33M"), "{e}");
        let e = [
            rec("@500001@4000002@33@M@@@.jpg"),
            rec("@500001@4000002@33@C@@@.jpg"),
        ];
        assert!(check_same_zone(&e).is_ok());
    }
}
