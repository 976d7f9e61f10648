//! A step's feature maps when training augments (`--augment`): each query through the query
//! transform and the backbone every time it is drawn (an augmented query cannot come from
//! the cache), and, when the step is flipped, every image's map of its mirror image (cached
//! once, beside the plain maps, since a map of a flipped image is not the flipped map).

use anyhow::{bail, ensure, Result};
use image::RgbImage;
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

use super::augment::Augment;
use super::cache::MapCache;
use crate::dataset::ImageRecord;
use crate::model::runtime::{Backbone, BackboneOutput};
use crate::model::FeatureMap;
use crate::query::decode::{open_image_for, DEFAULT_MAX_PIXELS};
use crate::rng::Rng;

/// Images run through the backbone at once.
const BATCH: usize = 16;

/// A map a step needs: a training query's or a database image's (record indices).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// Query record.
    Query(usize),
    /// Database record.
    Database(usize),
}

/// What augmenting needs during training.
pub struct Augmented<'a> {
    /// The transforms.
    pub augment: Augment,
    backbone: &'a dyn Backbone,
    query_paths: Vec<PathBuf>,
    /// Maps of the mirrored database images and queries (with `hflip`).
    flipped: Option<(MapCache, MapCache)>,
}

fn mirrored(img: RgbImage) -> RgbImage {
    image::imageops::flip_horizontal(&img)
}

/// The backbone's maps of `images`, in order.
fn through_backbone(backbone: &dyn Backbone, images: &[RgbImage]) -> Result<Vec<FeatureMap>> {
    let p = backbone.preprocess().clone();
    let mut out = Vec::with_capacity(images.len());
    for chunk in images.chunks(BATCH) {
        let mut input = vec![0f32; chunk.len() * p.input_len()];
        input
            .par_chunks_mut(p.input_len())
            .zip(chunk.par_iter())
            .for_each(|(slot, img)| p.write_tensor(img, slot));
        for o in backbone.run(&input, chunk.len())? {
            match o {
                BackboneOutput::FeatureMap(m) => out.push(m),
                BackboneOutput::Descriptor(_) => {
                    bail!("training needs a model that outputs feature maps")
                }
            }
        }
    }
    Ok(out)
}

fn open(path: &Path) -> Result<RgbImage> {
    open_image_for(path, DEFAULT_MAX_PIXELS, None)
}

impl<'a> Augmented<'a> {
    /// Ready to augment steps over the training `database` and `queries`; with `hflip`,
    /// caches the mirrored images' maps (within `budget` bytes).
    pub fn new(
        augment: Augment,
        backbone: &'a dyn Backbone,
        database: &[ImageRecord],
        queries: &[ImageRecord],
        budget: usize,
    ) -> Result<Augmented<'a>> {
        let paths =
            |r: &[ImageRecord]| -> Vec<PathBuf> { r.iter().map(|x| x.path.clone()).collect() };
        let flipped = if augment.hflip > 0.0 {
            let mut caches = Vec::new();
            for records in [database, queries] {
                let mut cache = MapCache::default();
                for group in paths(records).chunks(BATCH * 4) {
                    let images: Vec<RgbImage> = group
                        .par_iter()
                        .map(|p| open(p).map(mirrored))
                        .collect::<Result<_>>()?;
                    for m in through_backbone(backbone, &images)? {
                        cache.push(&m)?;
                    }
                }
                caches.push(cache);
            }
            let q = caches.pop().expect("two caches");
            let db = caches.pop().expect("two caches");
            let bytes = db.bytes() + q.bytes();
            ensure!(
                bytes <= budget,
                "--augment hflip: the mirrored images' maps need {:.0} MB, over what is left of \
                 --cache-mb ({:.0} MB)",
                bytes as f64 / 1e6,
                budget as f64 / 1e6
            );
            tracing::info!(
                "--augment hflip: maps of the {} mirrored training images cached ({:.1} MB)",
                db.len() + q.len(),
                bytes as f64 / 1e6
            );
            Some((db, q))
        } else {
            None
        };
        Ok(Augmented {
            augment,
            backbone,
            query_paths: paths(queries),
            flipped,
        })
    }

    /// The maps of `sources` for one step (flipped or not, drawn from `rng`) from the plain
    /// caches `database` and `queries` or their mirrored twins, and the seconds spent on
    /// augmented queries (decode, transform, backbone).
    pub fn step_maps(
        &self,
        sources: &[Source],
        (database, queries): (&MapCache, &MapCache),
        rng: &mut Rng,
    ) -> Result<(Vec<FeatureMap>, f64)> {
        let flip = self.augment.flip(rng);
        let (db, q) = match (&self.flipped, flip) {
            (Some((db, q)), true) => (db, q),
            _ => (database, queries),
        };
        let mut maps: Vec<Option<FeatureMap>> = sources
            .iter()
            .map(|s| match *s {
                Source::Database(d) => Some(db.get(d)),
                Source::Query(r) if !self.augment.changes_queries() => Some(q.get(r)),
                Source::Query(_) => None,
            })
            .collect();
        let started = Instant::now();
        let wanted: Vec<(usize, usize)> = sources
            .iter()
            .enumerate()
            .filter_map(|(i, s)| match *s {
                Source::Query(r) if maps[i].is_none() => Some((i, r)),
                _ => None,
            })
            .collect();
        if !wanted.is_empty() {
            let pre = self.backbone.preprocess();
            // One generator per query, drawn in order, so that threads do not change them.
            let seeds: Vec<u64> = wanted.iter().map(|_| rng.next_u64()).collect();
            let images: Vec<RgbImage> = wanted
                .par_iter()
                .zip(seeds)
                .map(|(&(_, r), seed)| -> Result<RgbImage> {
                    let img = open(&self.query_paths[r])?;
                    let out = self
                        .augment
                        .query(&img, pre.width, pre.height, &mut Rng::new(seed));
                    Ok(if flip { mirrored(out) } else { out })
                })
                .collect::<Result<_>>()?;
            for ((i, _), m) in wanted.iter().zip(through_backbone(self.backbone, &images)?) {
                maps[*i] = Some(m);
            }
        }
        let seconds = if wanted.is_empty() {
            0.0
        } else {
            started.elapsed().as_secs_f64()
        };
        Ok((
            maps.into_iter()
                .map(|m| m.expect("every map of the step is filled"))
                .collect(),
            seconds,
        ))
    }
}
