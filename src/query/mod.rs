//! The extraction pipeline: image → preprocessing → backbone → aggregation → PCA → unit
//! descriptor. The same [`Pipeline`] describes database images at index time and queries at
//! search time, from the [`PipelineConfig`] stored in the database.

pub mod build;
pub mod cancel;
pub mod crops;
pub mod decode;
pub mod decode_jpeg;
pub mod decode_png;
pub mod describe;
pub mod extract;
mod libjpeg;
pub mod test_time;

pub use decode::{
    decode_image, decode_image_for, decoded_size, image_size, open_image, open_image_for,
    DecodeError, DecodeLimits, DecodePlan, DEFAULT_MAX_PIXELS, DEFAULT_MAX_SCANS,
};
pub use decode_jpeg::DecodeTarget;

use crate::aggregate::{l2_normalize, pca::Pca, Aggregator};
use crate::index::PipelineBlob;
use crate::model::runtime::RuntimeOptions;
use crate::model::{Backbone, BackboneOutput, ModelCard};
use anyhow::{bail, Context, Result};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Identifies the model a database was built with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRef {
    /// Path of the ONNX file at index time.
    pub path: PathBuf,
    /// SHA-256 of the ONNX file, checked when the database is used.
    pub sha256: String,
    /// Preprocessing and output description.
    pub card: ModelCard,
}

/// Everything that turns an image into a database descriptor.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PipelineConfig {
    /// The backbone.
    pub model: ModelRef,
    /// Aggregation of feature maps (`None` when the model outputs descriptors).
    pub aggregator: Option<Aggregator>,
    /// Optional PCA fitted on the database descriptors.
    pub pca: Option<Pca>,
}

impl PipelineConfig {
    /// The configuration as the opaque blob a database stores.
    pub fn to_blob(&self) -> Result<PipelineBlob> {
        PipelineBlob::from_json(serde_json::to_string(self)?)
    }

    /// The configuration a database stored.
    pub fn from_blob(blob: &PipelineBlob) -> Result<Self> {
        serde_json::from_str(blob.json())
            .context("the database's pipeline is not one this build of vgloc reads")
    }

    /// Descriptor dimension for backbone outputs of `channels` channels (or dimensions).
    pub fn dim(&self, channels: usize) -> usize {
        match (&self.pca, &self.aggregator) {
            (Some(p), _) => p.out_dim,
            (None, Some(a)) => a.output_dim(channels),
            (None, None) => channels,
        }
    }
}

/// What [`Pipeline::open`] takes: a configuration, or the blob a database stores.
pub trait IntoPipelineConfig {
    /// The decoded configuration.
    fn into_pipeline_config(self) -> Result<PipelineConfig>;
}

impl IntoPipelineConfig for PipelineConfig {
    fn into_pipeline_config(self) -> Result<PipelineConfig> {
        Ok(self)
    }
}

impl IntoPipelineConfig for PipelineBlob {
    fn into_pipeline_config(self) -> Result<PipelineConfig> {
        PipelineConfig::from_blob(&self)
    }
}

/// Loads the backbone at `path` with `card` on the runtime of `runtime`, returning it with
/// the file's hash.
pub fn load_backbone(
    path: &Path,
    card: ModelCard,
    runtime: &RuntimeOptions,
) -> Result<(Arc<dyn Backbone>, String)> {
    let sha = crate::model::zoo::sha256_file(path)?;
    let backbone = crate::model::runtime::load(path, card, runtime)?;
    Ok((backbone, sha))
}

/// A loaded pipeline, ready to describe images.
pub struct Pipeline {
    /// The configuration (stored with the database).
    pub config: PipelineConfig,
    backbone: Arc<dyn Backbone>,
    /// The ONNX file the backbone was loaded from (for re-loading at another input size).
    model_path: PathBuf,
    /// The runtime it was loaded with (the same for re-loads).
    runtime: RuntimeOptions,
}

impl Pipeline {
    /// Joins a backbone with a fitted configuration (`runtime`: how to re-load it).
    pub fn new(
        config: PipelineConfig,
        backbone: Arc<dyn Backbone>,
        runtime: RuntimeOptions,
    ) -> Self {
        let model_path = config.model.path.clone();
        Pipeline {
            config,
            backbone,
            model_path,
            runtime,
        }
    }

    /// [`Pipeline::open_with`] on the default runtime (`auto`, one thread per run).
    pub fn open(config: impl IntoPipelineConfig, model_override: Option<&Path>) -> Result<Self> {
        Self::open_with(config, model_override, &RuntimeOptions::default())
    }

    /// Loads the model named in `config` (or `model_override`) on `runtime`, refusing a file
    /// whose hash differs from the one the database was built with.
    pub fn open_with(
        config: impl IntoPipelineConfig,
        model_override: Option<&Path>,
        runtime: &RuntimeOptions,
    ) -> Result<Self> {
        let config = config.into_pipeline_config()?;
        let path = model_override.unwrap_or(&config.model.path).to_path_buf();
        if !path.exists() {
            bail!(
                "model {} (used to build this database) is missing; pass --model PATH to point to it",
                path.display()
            );
        }
        let (backbone, sha) = load_backbone(&path, config.model.card.clone(), runtime)?;
        if sha != config.model.sha256 {
            bail!(
                "model {} has sha256 {sha}, but the database was built with {}: descriptors would not be comparable",
                path.display(),
                config.model.sha256
            );
        }
        Ok(Pipeline {
            config,
            backbone,
            model_path: path,
            runtime: *runtime,
        })
    }

    /// The ONNX file of the backbone (the `--model` override when one was given).
    pub fn model_path(&self) -> &Path {
        &self.model_path
    }

    /// The same pipeline with the backbone re-loaded for a `height × width` input (tract
    /// compiles a plan per input shape). Used by test-time methods that feed queries at
    /// another size than the database (single query, square crops). Refuses a model file
    /// that changed since this pipeline was opened.
    pub fn with_input_size(&self, height: usize, width: usize) -> Result<Pipeline> {
        let mut card = self.config.model.card.clone();
        card.preprocess.height = height;
        card.preprocess.width = width;
        // Crops are cut at this size by the caller: fed as they are.
        card.preprocess.fit = crate::model::Fit::Resize;
        let (backbone, sha) = load_backbone(&self.model_path, card, &self.runtime)
            .with_context(|| format!("loading the backbone at input size {height}×{width}"))?;
        if sha != self.config.model.sha256 {
            bail!(
                "model {} changed since the pipeline was opened (sha256 {sha})",
                self.model_path.display()
            );
        }
        Ok(Pipeline {
            config: self.config.clone(),
            backbone,
            model_path: self.model_path.clone(),
            runtime: self.runtime,
        })
    }

    /// The runtime options the backbone was loaded with.
    pub fn runtime(&self) -> &RuntimeOptions {
        &self.runtime
    }

    /// The backbone.
    pub fn backbone(&self) -> &Arc<dyn Backbone> {
        &self.backbone
    }

    /// Turns one backbone output into a unit descriptor.
    pub fn finish(&self, out: &BackboneOutput) -> Result<Vec<f32>> {
        let mut d = match (out, &self.config.aggregator) {
            (BackboneOutput::FeatureMap(fm), Some(agg)) => agg.aggregate(fm)?,
            (BackboneOutput::FeatureMap(_), None) => {
                bail!("the model outputs a feature map but no aggregator is set")
            }
            (BackboneOutput::Descriptor(v), _) => {
                let mut v = v.clone();
                l2_normalize(&mut v);
                v
            }
        };
        if let Some(pca) = &self.config.pca {
            if d.len() != pca.in_dim {
                bail!(
                    "descriptor of dimension {} does not fit the PCA fitted on dimension {}",
                    d.len(),
                    pca.in_dim
                );
            }
            d = pca.apply(&d);
        }
        Ok(d)
    }

    /// Describes one decoded image.
    pub fn describe_image(&self, img: &RgbImage) -> Result<Vec<f32>> {
        let p = self.backbone.preprocess();
        let mut input = vec![0f32; p.input_len()];
        p.write_tensor(img, &mut input);
        let out = self.backbone.run(&input, 1)?;
        self.finish(&out[0])
    }

    /// Describes image files in batches; returns `n × dim` descriptors.
    pub fn describe_paths(
        &self,
        paths: &[PathBuf],
        opts: &extract::ExtractOptions,
    ) -> Result<Vec<f32>> {
        if let Some(f) = self
            .config
            .model
            .card
            .transformer
            .and_then(|t| t.clip_frames())
        {
            anyhow::bail!(
                "model {} describes clips of {f} frames, not single images: build a sequence database with `vgloc index --seq-len {f}` (see --seq-aggregator clip)",
                self.config.model.card.name
            );
        }
        let mut all = Vec::new();
        extract::for_each_output(self.backbone.as_ref(), paths, opts, |_, out| {
            all.extend(self.finish(&out)?);
            Ok(())
        })?;
        Ok(all)
    }
}
