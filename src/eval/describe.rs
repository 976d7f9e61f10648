//! Describing and searching queries with a test method: crops are cut from the decoded
//! image, each input size gets its own compiled backbone, per-crop results are merged.

use super::crops;
use super::test_time::{mean_descriptor, merge_results, TestMethod, TestTimeOptions};
use crate::index::{Database, Neighbor, SearchParams};
use crate::query::extract::ExtractOptions;
use crate::query::{open_image, Pipeline};
use anyhow::Result;
use image::RgbImage;
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::time::{Duration, Instant};

/// Describes queries with a test method. Keeps one pipeline per input size, since the
/// backbone is compiled per shape, and counts backbone runs per size (for FLOPs).
pub struct QueryDescriber<'a> {
    base: &'a Pipeline,
    method: TestMethod,
    sized: HashMap<(usize, usize), Pipeline>,
    /// Images run through the backbone, by input `(height, width)`.
    pub runs: BTreeMap<(usize, usize), usize>,
}

impl<'a> QueryDescriber<'a> {
    /// A describer over `base`, the database's (hard-resize) pipeline.
    pub fn new(base: &'a Pipeline, method: TestMethod) -> Self {
        QueryDescriber {
            base,
            method,
            sized: HashMap::new(),
            runs: BTreeMap::new(),
        }
    }

    /// The database's input size `(height, width)`.
    pub fn base_size(&self) -> (usize, usize) {
        let p = self.base.backbone().preprocess();
        (p.height, p.width)
    }

    /// Descriptors of `imgs`, all of one input size, with one backbone call.
    fn run(&mut self, imgs: &[RgbImage]) -> Result<Vec<Vec<f32>>> {
        let (h, w) = (imgs[0].height() as usize, imgs[0].width() as usize);
        let size = (h, w);
        let pipe = if size == self.base_size() {
            self.base
        } else {
            if !self.sized.contains_key(&size) {
                let p = self.base.with_input_size(h, w)?;
                self.sized.insert(size, p);
            }
            &self.sized[&size]
        };
        let pre = pipe.backbone().preprocess();
        let mut input = vec![0f32; imgs.len() * pre.input_len()];
        for (img, slot) in imgs.iter().zip(input.chunks_mut(pre.input_len())) {
            pre.write_tensor(img, slot);
        }
        let outs = pipe.backbone().run(&input, imgs.len())?;
        *self.runs.entry(size).or_default() += imgs.len();
        outs.iter().map(|o| pipe.finish(o)).collect()
    }

    /// The descriptors of one decoded query: five for the per-crop methods, else one.
    pub fn describe(&mut self, img: &RgbImage) -> Result<Vec<Vec<f32>>> {
        let (h, w) = self.base_size();
        let side = h.min(w);
        match self.method {
            TestMethod::HardResize => self.run(&[crops::resize_to(img, h, w)]),
            TestMethod::SingleQuery => self.run(&[crops::resize_shorter(img, side)]),
            TestMethod::CentralCrop => self.run(&[crops::central_crop(img, h, w)]),
            TestMethod::FiveCrops => {
                let d = self.run(&crops::five_crops(img, side))?;
                Ok(vec![mean_descriptor(&d)])
            }
            TestMethod::NearestCrop | TestMethod::MajorityVoting => {
                self.run(&crops::five_crops(img, side))
            }
        }
    }
}

/// What [`describe_and_search`] produced.
pub struct QueryRun {
    /// Top-`k` neighbours of each query, after merging the crops.
    pub results: Vec<Vec<Neighbor>>,
    /// Decoding, cropping and describing all queries.
    pub extraction: Duration,
    /// Searching and merging.
    pub matching: Duration,
    /// Backbone runs by input `(height, width)`.
    pub runs: BTreeMap<(usize, usize), usize>,
}

/// Describes the images at `paths` with `tt`'s method and returns their top `k` in `db`.
/// `hard_resize` takes the batched extraction path used at index time.
pub fn describe_and_search(
    db: &Database,
    pipeline: &Pipeline,
    paths: &[PathBuf],
    k: usize,
    params: &SearchParams,
    extract: &ExtractOptions,
    tt: &TestTimeOptions,
) -> Result<QueryRun> {
    // Plan compilation is set-up, not per-query extraction time.
    crate::query::extract::warm_up(pipeline.backbone().as_ref(), paths.len(), extract)?;
    let t0 = Instant::now();
    let mut describer = QueryDescriber::new(pipeline, tt.method);
    let per_query: Vec<Vec<Vec<f32>>> = if tt.method == TestMethod::HardResize {
        let flat = pipeline.describe_paths(paths, extract)?;
        describer.runs.insert(describer.base_size(), paths.len());
        let dim = flat.len() / paths.len().max(1);
        flat.chunks(dim.max(1)).map(|d| vec![d.to_vec()]).collect()
    } else {
        let bar = if extract.progress.is_empty() {
            indicatif::ProgressBar::hidden()
        } else {
            indicatif::ProgressBar::new(paths.len() as u64)
        };
        let mut all = Vec::with_capacity(paths.len());
        // Decoding in parallel, the backbone (itself multithreaded) one query at a time.
        for chunk in paths.chunks(extract.batch_size.max(1)) {
            let imgs: Vec<RgbImage> = chunk
                .par_iter()
                .map(|p| open_image(p, extract.max_pixels))
                .collect::<Result<_>>()?;
            for img in &imgs {
                all.push(describer.describe(img)?);
            }
            bar.inc(chunk.len() as u64);
        }
        bar.finish_and_clear();
        all
    };
    let extraction = t0.elapsed();
    let t1 = Instant::now();
    let flat: Vec<f32> = per_query.iter().flatten().flatten().copied().collect();
    let depth = tt.method.search_depth(k);
    let hits = db.search_with(&flat, depth, params)?;
    let metric = db.index().metric();
    let mut hits = hits.into_iter();
    let results = per_query
        .iter()
        .map(|descs| {
            let lists: Vec<Vec<Neighbor>> = hits.by_ref().take(descs.len()).collect();
            merge_results(&lists, k, tt, metric)
        })
        .collect();
    Ok(QueryRun {
        results,
        extraction,
        matching: t1.elapsed(),
        runs: describer.runs,
    })
}
