//! Extraction over image files: decoding groups of images in parallel, the backbone on
//! batches of `batch_size`, as many batches at a time as the cores allow at the backbone's
//! threads per run (one each by default: tract and onnxruntime both describe more images
//! per second as parallel single-threaded runs than as one multi-threaded run), a progress
//! bar on stderr.

use super::crops::decode_target;
use super::decode::{open_image_for, DEFAULT_MAX_PIXELS};
use super::test_time::TestMethod;
use crate::model::runtime::RuntimeOptions;
use crate::model::{Backbone, BackboneOutput};
use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use rayon::prelude::*;
use std::path::PathBuf;

/// Images per backbone call by default. One: tract runs a batch of 8 slower per image than
/// single images (EfficientNet-Lite0 at 120×160, 2 threads: 16.5 vs 11.2 ms/image;
/// ResNet-18 conv4: 32.7 vs 15.7; `vgloc bench extract --batch B`).
pub const DEFAULT_BATCH_SIZE: usize = 1;

/// Images decoded in parallel before they go through the backbone, whatever the batch.
pub const DECODE_GROUP: usize = 8;

/// How to run extraction.
#[derive(Debug, Clone)]
pub struct ExtractOptions {
    /// Images per backbone call.
    pub batch_size: usize,
    /// Label of the progress bar (empty: no bar).
    pub progress: String,
    /// Largest accepted image, in pixels.
    pub max_pixels: u64,
    /// The backbone's runtime and threads.
    pub runtime: RuntimeOptions,
    /// Decode a JPEG at least twice the network input at 1/2, 1/4 or 1/8 scale
    /// ([`super::decode_jpeg`]; the default). `false`: every pixel, then the resize.
    pub reduced_jpeg: bool,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        ExtractOptions {
            batch_size: DEFAULT_BATCH_SIZE,
            progress: String::new(),
            max_pixels: DEFAULT_MAX_PIXELS,
            runtime: RuntimeOptions::default(),
            reduced_jpeg: true,
        }
    }
}

fn progress_bar(len: usize, label: &str) -> ProgressBar {
    if label.is_empty() {
        return ProgressBar::hidden();
    }
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} {per_sec} eta {eta}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(label.to_string());
    bar
}

/// Prepares the backbone for the batch sizes [`for_each_output`] will use on `n` images.
pub fn warm_up(backbone: &dyn Backbone, n: usize, opts: &ExtractOptions) -> Result<()> {
    let batch = opts.batch_size.max(1);
    for b in [batch.min(n), n % batch] {
        if b > 0 {
            backbone.warm_up(b)?;
        }
    }
    Ok(())
}

/// Runs the backbone over `paths` in order, calling `f(index, output)` for each image.
pub fn for_each_output(
    backbone: &dyn Backbone,
    paths: &[PathBuf],
    opts: &ExtractOptions,
    mut f: impl FnMut(usize, BackboneOutput) -> Result<()>,
) -> Result<()> {
    let p = backbone.preprocess().clone();
    let (h, w) = p.largest_size();
    let target = opts
        .reduced_jpeg
        .then(|| decode_target(TestMethod::HardResize, h, w));
    let bar = progress_bar(paths.len(), &opts.progress);
    let batch = opts.batch_size.max(1);
    // Batches run at once: the cores divided by the threads of one run.
    let workers = (rayon::current_num_threads() / backbone.threads().per_run).max(1);
    // A whole number of batches per decoded group, so batches never straddle two groups,
    // and enough of them to keep every worker busy.
    let group = batch * DECODE_GROUP.max(workers).div_ceil(batch);
    for (g, chunk) in paths.chunks(group).enumerate() {
        let mut input = vec![0f32; chunk.len() * p.input_len()];
        input
            .par_chunks_mut(p.input_len())
            .zip(chunk.par_iter())
            .try_for_each(|(slot, path)| -> Result<()> {
                let img = open_image_for(path, opts.max_pixels, target)?;
                p.write_tensor(&img, slot);
                Ok(())
            })?;
        let per_batch = batch * p.input_len();
        let run = |tensor: &[f32]| backbone.run(tensor, tensor.len() / p.input_len());
        let outputs: Vec<Vec<BackboneOutput>> = if workers > 1 {
            let tensors: Vec<&[f32]> = input.chunks(per_batch).collect();
            tensors
                .par_iter()
                .with_max_len(1)
                .map(|t| run(t))
                .collect::<Result<_>>()?
        } else {
            input.chunks(per_batch).map(run).collect::<Result<_>>()?
        };
        for (b, outs) in outputs.into_iter().enumerate() {
            for (i, out) in outs.into_iter().enumerate() {
                f(g * group + b * batch + i, out)?;
            }
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    Ok(())
}
