//! Building a database: fit the aggregator (NetVLAD needs local features from database
//! images), describe every database image, optionally fit PCA, keep the metadata.

use super::extract::{for_each_output, ExtractOptions};
use super::{load_backbone, ModelRef, Pipeline, PipelineConfig};
use crate::aggregate::{pca::Pca, Aggregator, AggregatorSpec};
use crate::dataset::{check_same_zone, ImageRecord};
use crate::index::{Database, DbMeta, Metric};
use crate::model::{Backbone, BackboneOutput, FeatureMap, ModelCard};
use crate::rng::Rng;
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// Local features DVGB samples per image when fitting NetVLAD.
const NETVLAD_FEATURES_PER_IMAGE: usize = 100;

/// What to build.
#[derive(Debug, Clone)]
pub struct BuildOptions {
    /// Aggregation to use for feature maps.
    pub aggregator: AggregatorSpec,
    /// PCA output dimension (whitened), if any.
    pub pca_dim: Option<usize>,
    /// Similarity of the database.
    pub metric: Metric,
    /// Extraction settings.
    pub extract: ExtractOptions,
}

/// Describes `records` with the model at `model_path` and returns the database.
pub fn build_database(
    model_path: &Path,
    card: ModelCard,
    records: Vec<ImageRecord>,
    opts: &BuildOptions,
) -> Result<Database> {
    if records.is_empty() {
        bail!("the database folder has no images");
    }
    check_same_zone(&records)?;
    let paths: Vec<PathBuf> = records.iter().map(|r| r.path.clone()).collect();
    let mut pipeline = fitted_pipeline(model_path, card, &paths, opts)?;
    let eo = ExtractOptions {
        progress: "database".into(),
        ..opts.extract.clone()
    };
    let mut descriptors = pipeline.describe_paths(&paths, &eo)?;
    let mut dim = descriptors.len() / records.len();
    if let Some(out_dim) = opts.pca_dim {
        let pca = Pca::fit(&descriptors, dim, out_dim, true)
            .context("fitting PCA on the database descriptors")?;
        descriptors = pca.apply_batch(&descriptors, records.len());
        dim = out_dim;
        pipeline.config.pca = Some(pca);
    }
    assemble(pipeline.config, opts.metric, dim, records, descriptors)
}

/// Loads the backbone at `model_path` and fits its aggregator on the images at `paths`
/// (when the model gives feature maps): the pipeline a database of those images is
/// described with (no PCA yet).
pub(crate) fn fitted_pipeline(
    model_path: &Path,
    card: ModelCard,
    paths: &[PathBuf],
    opts: &BuildOptions,
) -> Result<Pipeline> {
    let (backbone, sha256) = load_backbone(model_path, card.clone(), &opts.extract.runtime)?;
    let aggregator = match card.output {
        crate::model::OutputKind::Descriptor => None,
        crate::model::OutputKind::FeatureMap => {
            Some(fit_aggregator(backbone.as_ref(), paths, opts)?)
        }
    };
    let model = ModelRef {
        path: absolute(model_path),
        sha256,
        card,
    };
    Ok(Pipeline::new(
        PipelineConfig {
            model,
            aggregator,
            pca: None,
        },
        backbone,
        opts.extract.runtime,
    ))
}

/// Fits the aggregator of `opts` on local features of the images at `paths` (NetVLAD; an
/// aggregator that needs no training is built as it is).
pub(crate) fn fit_aggregator(
    backbone: &dyn Backbone,
    paths: &[PathBuf],
    opts: &BuildOptions,
) -> Result<Aggregator> {
    let spec = &opts.aggregator;
    if !spec.needs_training() {
        return spec.build(&[]).context("fitting the aggregator");
    }
    // NetVLAD's k-means, as DVGB: ~sample_size features, 100 from each of ceil(sample/100)
    // random images. The other heads read one whole map's shape (MixVPR's weights are sized
    // by its height and width, which a map of sampled locations does not have).
    let (subset, label): (Vec<PathBuf>, &str) = if spec.needs_samples() {
        let images = spec.sample_size.div_ceil(NETVLAD_FEATURES_PER_IMAGE).max(1);
        let mut pick = Rng::new(spec.seed).sample_indices(paths.len(), images);
        pick.sort_unstable();
        (
            pick.iter().map(|&i| paths[i].clone()).collect(),
            "clustering",
        )
    } else {
        (paths.iter().take(1).cloned().collect(), "")
    };
    let eo = ExtractOptions {
        progress: label.into(),
        ..opts.extract.clone()
    };
    let mut training = Vec::with_capacity(subset.len());
    let mut rng = Rng::new(spec.seed ^ 0x5eed);
    for_each_output(backbone, &subset, &eo, |_, out| {
        if let BackboneOutput::FeatureMap(fm) = out {
            training.push(if spec.needs_samples() {
                // Keep only the sampled locations: full maps of 500 images at
                // 480×640 would hold gigabytes for a few megabytes of samples.
                let locs = rng.sample_indices(fm.locations(), NETVLAD_FEATURES_PER_IMAGE);
                keep_locations(&fm, &locs)
            } else {
                fm
            });
        }
        Ok(())
    })?;
    spec.build(&training).context("fitting the aggregator")
}

/// The database of `descriptors` (`dim` each, one per record) described by `pipeline`.
pub(crate) fn assemble(
    pipeline: PipelineConfig,
    metric: Metric,
    dim: usize,
    records: Vec<ImageRecord>,
    descriptors: Vec<f32>,
) -> Result<Database> {
    let meta = DbMeta {
        vgloc_version: env!("CARGO_PKG_VERSION").to_string(),
        pipeline: pipeline.to_blob()?,
        metric,
        dim,
        records,
    };
    Database::new(meta, descriptors)
}

/// A 1×n feature map of the given locations of `fm`.
fn keep_locations(fm: &FeatureMap, locs: &[usize]) -> FeatureMap {
    let hw = fm.locations();
    let mut data = Vec::with_capacity(fm.channels * locs.len());
    for c in 0..fm.channels {
        data.extend(locs.iter().map(|&l| fm.data[c * hw + l]));
    }
    FeatureMap {
        channels: fm.channels,
        height: 1,
        width: locs.len(),
        data,
        token: None,
    }
}

fn absolute(p: &Path) -> PathBuf {
    std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf())
}
