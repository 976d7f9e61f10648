//! `vgloc synth`: a deterministic synthetic city, written as a geotagged street-view
//! dataset (`images/test/database`, `images/test/queries`, and with `splits` also
//! `images/{train,val}/...`, districts of their own).
//!
//! The city is a set of straight streets lined with buildings, each with its own façade
//! design (colour, window grid, shutters, shop signs, cornices), plus trees, lamps and
//! road signs. A database image is taken every 10 m along the query-visited streets and
//! along extra distractor streets that no query visits. Each query re-shoots a visited
//! place a few metres and degrees off, under another time of day, season or weather,
//! with a phone-like camera and cars or pedestrians in front; its file name carries its
//! own position. Everything derives from the seed through [`crate::rng::Rng`] streams,
//! one per street and per image, so the output does not depend on the thread count.

mod building;
mod city;
mod facade;
mod noise;
mod occlude;
mod photo;
mod props;
mod render;
#[cfg(test)]
mod tests;

pub use crate::dataset::utm::{band_letter, Utm};

use crate::rng::Rng;
use anyhow::{bail, ensure, Context, Result};
use city::City;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use rayon::prelude::*;
use render::{Camera, Scene};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Parameters of a synthetic city; the same config always gives the same bytes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SynthConfig {
    /// Seed of every random choice.
    pub seed: u64,
    /// Database places visited by queries (the distractors come on top).
    pub places: usize,
    /// Image height in pixels.
    pub height: u32,
    /// Image width in pixels.
    pub width: u32,
    /// Extra database-only places, as a fraction of `places`.
    pub distractor_fraction: f32,
    /// Queries per visited place.
    pub queries_per_place: usize,
    /// JPEG quality of the written images, 1..=100.
    pub jpeg_quality: u8,
    /// Splits written (`train`, `val`, `test`), each a district of its own, so that no
    /// test place is seen in training. `test` is the city of `seed`, as before splits.
    pub splits: Vec<String>,
}

/// The splits a dataset may have, in the order the districts lie north of the origin.
pub const SPLITS: [&str; 3] = ["test", "train", "val"];

/// How far north of each other the districts of the splits lie (far beyond any positive).
const SPLIT_SPACING: f64 = 20_000.0;

impl SynthConfig {
    /// The configuration that renders `split` (its own seed and district; `test` is
    /// `self`). The split must be one of [`SPLITS`].
    fn for_split(&self, split: &str) -> (SynthConfig, f64) {
        let index = SPLITS.iter().position(|s| *s == split).unwrap_or(0);
        let seed = if index == 0 {
            self.seed
        } else {
            Rng::derive(self.seed, (5 << 48) | index as u64).next_u64()
        };
        let cfg = SynthConfig {
            seed,
            ..self.clone()
        };
        (cfg, index as f64 * SPLIT_SPACING)
    }
}

impl Default for SynthConfig {
    fn default() -> Self {
        SynthConfig {
            seed: 0,
            places: 200,
            height: 240,
            width: 320,
            distractor_fraction: 0.3,
            queries_per_place: 1,
            jpeg_quality: 90,
            splits: vec!["test".into()],
        }
    }
}

impl SynthConfig {
    /// Checks the ranges; the error says which field is wrong.
    pub fn validate(&self) -> Result<()> {
        ensure!(
            self.places >= 1,
            "synth: places must be at least 1 (got {})",
            self.places
        );
        ensure!(
            self.places <= 1_000_000,
            "synth: places must be at most 1000000 (got {})",
            self.places
        );
        for (name, v) in [("width", self.width), ("height", self.height)] {
            ensure!(
                (32..=4096).contains(&v),
                "synth: {name} must be between 32 and 4096 pixels (got {v})"
            );
        }
        let f = self.distractor_fraction;
        ensure!(
            f.is_finite() && (0.0..=5.0).contains(&f),
            "synth: distractor_fraction must be in [0, 5] (got {f})"
        );
        let q = self.queries_per_place;
        ensure!(
            (1..=64).contains(&q),
            "synth: queries_per_place must be between 1 and 64 (got {q})"
        );
        let j = self.jpeg_quality;
        ensure!(
            (1..=100).contains(&j),
            "synth: jpeg_quality must be between 1 and 100 (got {j})"
        );
        ensure!(
            !self.splits.is_empty(),
            "synth: splits must name at least one split"
        );
        for (i, s) in self.splits.iter().enumerate() {
            ensure!(
                SPLITS.contains(&s.as_str()),
                "synth: unknown split '{s}': expected train, val or test"
            );
            ensure!(
                !self.splits[..i].contains(s),
                "synth: split '{s}' given twice"
            );
        }
        Ok(())
    }

    /// Number of distractor (database-only) places.
    pub fn distractors(&self) -> usize {
        (self.places as f64 * f64::from(self.distractor_fraction)).round() as usize
    }

    /// Total database size: visited places plus distractors.
    pub fn database_size(&self) -> usize {
        self.places + self.distractors()
    }
}

/// What [`generate`] wrote.
#[derive(Debug, Clone, Serialize)]
pub struct SynthSummary {
    /// Database images written.
    pub database: usize,
    /// Query images written.
    pub queries: usize,
    /// The output root (the `out` argument).
    pub root: PathBuf,
}

/// The standard dataset file name:
/// `@east@north@zone@letter@lat@lon@id@@@@@@@.jpg` (2 decimals for metres, 7 for degrees).
pub fn file_name(pos: &Utm, id: &str) -> String {
    let (lat, lon) = pos.to_lat_lon();
    format!(
        "@{:.2}@{:.2}@{}@{}@{:.7}@{:.7}@{}@@@@@@@.jpg",
        pos.easting, pos.northing, pos.zone, pos.letter, lat, lon, id
    )
}

/// Place id in file names: `p0007` for database place 7, `p0007q0` for its first query.
pub fn place_id(place: usize, query_variant: Option<usize>) -> String {
    match query_variant {
        None => format!("p{place:04}"),
        Some(v) => format!("p{place:04}q{v}"),
    }
}

const DEG: f32 = std::f32::consts::PI / 180.0;

/// Renders one image of `city` and returns it with the camera's true position.
fn shoot(
    cfg: &SynthConfig,
    city: &City,
    place: usize,
    query_variant: Option<usize>,
) -> (image::RgbImage, Utm) {
    let p = &city.places[place];
    let st = &city.streets[p.street];
    let (mut rng, cond, cam, target, fx) = match query_variant {
        None => {
            let mut rng = Rng::derive(cfg.seed, (2 << 48) | place as u64);
            let cond = photo::database(&mut Rng::derive(cfg.seed, (4 << 48) | p.street as u64));
            let cam = Camera {
                x: st.cam_x,
                y: p.s,
                h: st.cam_h,
                yaw: st.cam_yaw + rng.normal() * DEG,
                hfov: 70.0 * DEG,
                pitch: rng.normal() * 0.8 * DEG,
            };
            // Some database shots have a parked car or a passer-by too.
            let target = if rng.f32() < 0.4 {
                rng.range_f32(0.0, 0.08)
            } else {
                0.0
            };
            let fx = photo::PhotoFx::database(&mut rng);
            (rng, cond, cam, target, fx)
        }
        Some(v) => {
            let mut rng = Rng::derive(cfg.seed, (3 << 48) | ((place as u64) << 8) | v as u64);
            let cond = photo::query(&mut rng);
            let lane = st.half_width - st.sidewalk - 0.8;
            let pedestrian = rng.f32() < 0.5;
            let cam = Camera {
                x: (st.cam_x + rng.normal()).clamp(-lane, lane),
                y: p.s + (rng.normal() * 2.5).clamp(-6.0, 6.0),
                h: if pedestrian {
                    rng.range_f32(1.6, 1.9)
                } else {
                    rng.range_f32(2.0, 2.6)
                },
                yaw: st.cam_yaw + (rng.normal() * 4.0).clamp(-10.0, 10.0) * DEG,
                hfov: rng.range_f32(64.0, 76.0) * DEG,
                pitch: (rng.normal() * 1.5).clamp(-4.0, 4.0) * DEG,
            };
            let target = rng.range_f32(0.05, 0.25);
            let fx = photo::PhotoFx::query(&mut rng, cond.night.is_some());
            (rng, cond, cam, target, fx)
        }
    };
    let (w, h) = (cfg.width as usize, cfg.height as usize);
    let view = occlude::View {
        cam_h: cam.h,
        hfov: cam.hfov,
        pitch: cam.pitch,
        aspect: h as f32 / w as f32,
        cam_x: cam.x,
        yaw: cam.yaw,
        road: st.half_width - st.sidewalk,
        street: st.half_width,
    };
    let occluders = occlude::scatter(&mut rng, &view, target);
    let scene = Scene {
        street: st,
        cam: &cam,
        cond: &cond,
        occluders: &occluders,
    };
    let buf = render::render(&scene, w, h);
    (
        fx.develop(buf, w, h, &mut rng),
        city.utm(p.street, cam.x, cam.y),
    )
}

/// Like [`render_place`], with bad arguments reported as errors.
pub fn try_render_place(
    cfg: &SynthConfig,
    place: usize,
    query_variant: Option<usize>,
) -> Result<(image::RgbImage, Utm)> {
    cfg.validate()?;
    let n = cfg.database_size();
    ensure!(
        place < n,
        "synth: place {place} out of range (the database has {n} places)"
    );
    if let Some(v) = query_variant {
        ensure!(
            place < cfg.places,
            "synth: place {place} is a distractor; queries exist only for places < {}",
            cfg.places
        );
        ensure!(
            v < cfg.queries_per_place,
            "synth: query variant {v} out of range (queries_per_place = {})",
            cfg.queries_per_place
        );
    }
    let city = City::new(cfg.seed, cfg.places, cfg.distractors(), 0.0);
    Ok(shoot(cfg, &city, place, query_variant))
}

/// Renders one image in memory: database place `place` (`0..places` are query-visited,
/// then the distractors) or, with `Some(v)`, that place's query `v`. Returns the image
/// and the camera's true position (what its file name would carry). Identical to the
/// file [`generate`] writes, before JPEG compression.
///
/// # Panics
/// If the config is invalid or the place/variant is out of range (see [`try_render_place`]).
pub fn render_place(
    cfg: &SynthConfig,
    place: usize,
    query_variant: Option<usize>,
) -> (image::RgbImage, Utm) {
    try_render_place(cfg, place, query_variant).unwrap_or_else(|e| panic!("{e:#}"))
}

fn is_image(p: &Path) -> bool {
    let ext = p
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase);
    matches!(ext.as_deref(), Some("jpg" | "jpeg" | "png" | "webp"))
}

fn images_in(dir: &Path) -> Result<Vec<PathBuf>> {
    if !dir.exists() {
        return Ok(Vec::new());
    }
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let p = e?.path();
        if p.is_file() && is_image(&p) {
            out.push(p);
        }
    }
    Ok(out)
}

/// Writes the city under `out` (creating directories): for each split S of `cfg.splits`,
/// `out/images/S/database` and `out/images/S/queries`, then `out/synth.json` (the config,
/// written last, so a city with a matching `synth.json` is complete). Refuses if a database
/// or query folder already holds images, unless `overwrite`, which first deletes them.
pub fn generate(cfg: &SynthConfig, out: &Path, overwrite: bool) -> Result<SynthSummary> {
    cfg.validate()?;
    let dirs: Vec<(PathBuf, PathBuf)> = cfg
        .splits
        .iter()
        .map(|s| {
            let d = out.join("images").join(s);
            (d.join("database"), d.join("queries"))
        })
        .collect();
    let mut old = Vec::new();
    for (db, q) in &dirs {
        old.extend(images_in(db)?);
        old.extend(images_in(q)?);
    }
    if !old.is_empty() {
        if !overwrite {
            bail!(
                "synth: {} already contains {} images (pass overwrite to replace them)",
                out.join("images").display(),
                old.len()
            );
        }
        for p in &old {
            std::fs::remove_file(p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    let meta = out.join("synth.json");
    if meta.exists() {
        std::fs::remove_file(&meta).with_context(|| format!("removing {}", meta.display()))?;
    }
    let started = std::time::Instant::now();
    let (mut database, mut queries) = (0, 0);
    for (split, (db_dir, q_dir)) in cfg.splits.iter().zip(&dirs) {
        let (split_cfg, north) = cfg.for_split(split);
        database += write_split(&split_cfg, north, db_dir, q_dir)?;
        queries += cfg.places * cfg.queries_per_place;
    }
    std::fs::write(&meta, serde_json::to_string_pretty(cfg)?)
        .with_context(|| format!("writing {}", meta.display()))?;
    tracing::info!(database, queries, secs = started.elapsed().as_secs_f32(), root = %out.display(), "synthetic city written");
    Ok(SynthSummary {
        database,
        queries,
        root: out.to_path_buf(),
    })
}

/// Renders one split's city into `db_dir` and `q_dir`; returns its database size.
fn write_split(cfg: &SynthConfig, north: f64, db_dir: &Path, q_dir: &Path) -> Result<usize> {
    for d in [db_dir, q_dir] {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    let city = City::new(cfg.seed, cfg.places, cfg.distractors(), north);
    let mut jobs: Vec<(usize, Option<usize>)> = (0..city.places.len()).map(|p| (p, None)).collect();
    jobs.extend(
        (0..cfg.places).flat_map(|p| (0..cfg.queries_per_place).map(move |v| (p, Some(v)))),
    );
    let bar = ProgressBar::with_draw_target(Some(jobs.len() as u64), ProgressDrawTarget::stderr());
    if let Ok(style) = ProgressStyle::with_template("synth {bar:40} {pos}/{len} images ({eta})") {
        bar.set_style(style);
    }
    jobs.par_iter()
        .try_for_each(|&(place, variant)| -> Result<()> {
            let (img, pos) = shoot(cfg, &city, place, variant);
            let dir = if variant.is_some() { q_dir } else { db_dir };
            let path = dir.join(file_name(&pos, &place_id(place, variant)));
            let mut bytes = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, cfg.jpeg_quality)
                .encode_image(&img)
                .context("encoding JPEG")?;
            std::fs::write(&path, bytes).with_context(|| format!("writing {}", path.display()))?;
            bar.inc(1);
            Ok(())
        })?;
    bar.finish_and_clear();
    Ok(city.places.len())
}
