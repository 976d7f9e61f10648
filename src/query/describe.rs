//! Describing and searching queries with a test method: crops are cut from the decoded
//! image, each input size gets its own compiled backbone, per-crop results are merged.

use super::crops;
use super::test_time::{mean_descriptor, merge_results, TestMethod, TestTimeOptions};
use crate::index::{Database, GeoPrior, Neighbor, SearchParams};
use crate::query::extract::ExtractOptions;
use crate::query::{open_image_for, Pipeline};
use anyhow::Result;
use image::RgbImage;
use rayon::prelude::*;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Pipelines compiled for input sizes other than the database's, shared by describers (the
/// backbone is compiled per input shape, which is expensive). Holds at most `capacity`
/// sizes and evicts the least recently used one past it; a pipeline in use stays valid
/// after eviction (it is reference-counted). Sizes are the only key: one cache serves one
/// base pipeline.
pub struct PipelineCache {
    capacity: usize,
    inner: Mutex<CacheState>,
}

#[derive(Default)]
struct CacheState {
    /// Pipeline and last use (a tick of `clock`) per `(height, width)`.
    entries: HashMap<(usize, usize), (Arc<Pipeline>, u64)>,
    clock: u64,
    compiled: u64,
}

impl PipelineCache {
    /// A cache of at most `capacity` (at least 1) sizes.
    pub fn new(capacity: usize) -> Self {
        PipelineCache {
            capacity: capacity.max(1),
            inner: Mutex::new(CacheState::default()),
        }
    }

    /// A cache that never evicts (one evaluation run sees few sizes per query set).
    pub fn unbounded() -> Self {
        Self::new(usize::MAX)
    }

    fn state(&self) -> std::sync::MutexGuard<'_, CacheState> {
        // The state stays consistent whatever panicked while it was held.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// `base` compiled for `height × width`, compiled now when not cached. Compiling
    /// happens outside the lock, so other sizes stay available meanwhile.
    pub fn get(&self, base: &Pipeline, height: usize, width: usize) -> Result<Arc<Pipeline>> {
        let key = (height, width);
        {
            let mut st = self.state();
            st.clock += 1;
            let now = st.clock;
            if let Some((p, used)) = st.entries.get_mut(&key) {
                *used = now;
                return Ok(p.clone());
            }
        }
        let compiled = Arc::new(base.with_input_size(height, width)?);
        let mut st = self.state();
        st.clock += 1;
        st.compiled += 1;
        let now = st.clock;
        // Another thread may have compiled the same size meanwhile: keep the first.
        if let Some((p, used)) = st.entries.get_mut(&key) {
            *used = now;
            return Ok(p.clone());
        }
        while st.entries.len() >= self.capacity {
            let Some(oldest) = st
                .entries
                .iter()
                .min_by_key(|(_, (_, u))| *u)
                .map(|(k, _)| *k)
            else {
                break;
            };
            st.entries.remove(&oldest);
        }
        st.entries.insert(key, (compiled.clone(), now));
        Ok(compiled)
    }

    /// Sizes cached now.
    pub fn len(&self) -> usize {
        self.state().entries.len()
    }

    /// True when no size is cached.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Pipelines compiled since the cache was made (evicted ones included).
    pub fn compiled(&self) -> u64 {
        self.state().compiled
    }
}

enum CacheRef<'a> {
    Own(PipelineCache),
    Shared(&'a PipelineCache),
}

/// Describes queries with a test method. Gets one pipeline per input size from a
/// [`PipelineCache`] (its own, or a shared one), and counts backbone runs per size (for FLOPs).
pub struct QueryDescriber<'a> {
    base: &'a Pipeline,
    method: TestMethod,
    sized: CacheRef<'a>,
    /// Images run through the backbone, by input `(height, width)`.
    pub runs: BTreeMap<(usize, usize), usize>,
}

impl<'a> QueryDescriber<'a> {
    /// A describer over `base`, the database's (hard-resize) pipeline, with its own cache.
    pub fn new(base: &'a Pipeline, method: TestMethod) -> Self {
        Self::with_sized(base, method, CacheRef::Own(PipelineCache::unbounded()))
    }

    /// A describer over `base` that takes its sized pipelines from `cache` (shared between
    /// describers, e.g. the requests of a server).
    pub fn with_cache(base: &'a Pipeline, method: TestMethod, cache: &'a PipelineCache) -> Self {
        Self::with_sized(base, method, CacheRef::Shared(cache))
    }

    fn with_sized(base: &'a Pipeline, method: TestMethod, sized: CacheRef<'a>) -> Self {
        QueryDescriber {
            base,
            method,
            sized,
            runs: BTreeMap::new(),
        }
    }

    /// The database's input size `(height, width)`.
    pub fn base_size(&self) -> (usize, usize) {
        let p = self.base.backbone().preprocess();
        (p.height, p.width)
    }

    /// Descriptors of `imgs`, all of one input size, one backbone call each.
    fn run(&mut self, imgs: &[RgbImage]) -> Result<Vec<Vec<f32>>> {
        let (h, w) = (imgs[0].height() as usize, imgs[0].width() as usize);
        let size = (h, w);
        let owned;
        let pipe = if size == self.base_size() {
            self.base
        } else {
            let cache = match &self.sized {
                CacheRef::Own(c) => c,
                CacheRef::Shared(c) => *c,
            };
            owned = cache.get(self.base, h, w)?;
            &*owned
        };
        let pre = pipe.backbone().preprocess();
        let mut input = vec![0f32; pre.input_len()];
        let mut out = Vec::with_capacity(imgs.len());
        // One crop per backbone call: tract is faster per image unbatched (see
        // `query::extract::DEFAULT_BATCH_SIZE`).
        for img in imgs {
            pre.write_tensor(img, &mut input);
            for o in pipe.backbone().run(&input, 1)? {
                out.push(pipe.finish(&o)?);
            }
        }
        *self.runs.entry(size).or_default() += imgs.len();
        Ok(out)
    }

    /// The descriptors of one decoded query: five for the per-crop methods, else one.
    pub fn describe(&mut self, img: &RgbImage) -> Result<Vec<Vec<f32>>> {
        let (h, w) = self.base_size();
        let side = h.min(w);
        match self.method {
            // The backbone's own fit (a rounding fit resizes twice).
            TestMethod::HardResize => {
                let fitted = self
                    .base
                    .backbone()
                    .preprocess()
                    .fit_image(img)
                    .into_owned();
                self.run(&[fitted])
            }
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
    describe_and_search_near(db, pipeline, paths, k, params, extract, tt, None)
}

/// As [`describe_and_search`], each query ranked only among the database images inside
/// its own geographic prior when `priors` (one per path) are given.
#[allow(clippy::too_many_arguments)]
pub fn describe_and_search_near(
    db: &Database,
    pipeline: &Pipeline,
    paths: &[PathBuf],
    k: usize,
    params: &SearchParams,
    extract: &ExtractOptions,
    tt: &TestTimeOptions,
    priors: Option<&[GeoPrior]>,
) -> Result<QueryRun> {
    anyhow::ensure!(
        priors.is_none_or(|p| p.len() == paths.len()),
        "one geographic prior per query is needed"
    );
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
        let (h, w) = describer.base_size();
        let target = extract
            .reduced_jpeg
            .then(|| crops::decode_target(tt.method, h, w));
        // Decoding in parallel, the backbone (itself multithreaded) one query at a time.
        for chunk in paths.chunks(crate::query::extract::DECODE_GROUP) {
            let imgs: Vec<RgbImage> = chunk
                .par_iter()
                .map(|p| open_image_for(p, extract.max_pixels, target))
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
    let hits = match priors {
        None => db.search_with(&flat, depth, params)?,
        Some(priors) => {
            // Each query's crops share its prior.
            let mut hits = Vec::with_capacity(flat.len() / db.meta.dim.max(1));
            let mut at = 0;
            for (descs, prior) in per_query.iter().zip(priors) {
                let n: usize = descs.iter().map(Vec::len).sum();
                hits.extend(db.search_near(&flat[at..at + n], depth, prior)?);
                at += n;
            }
            hits
        }
    };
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
