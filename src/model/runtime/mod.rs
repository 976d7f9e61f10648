//! Backbone runtimes: the engines that run an ONNX network. [`tract`] is built in and needs
//! nothing installed; [`onnxruntime`] runs the same file through the onnxruntime library,
//! opened at run time ([`library`]). [`load`] picks one from a [`RuntimeChoice`].
//!
//! Threads: every run uses `per_run` intra-op threads, except a run that finds no other run
//! in flight, which uses `solo` (the lowest latency of a lone request). Callers that run
//! many images (index, eval, a loaded server) run `cores / per_run` of them in parallel, so
//! the cores stay busy without oversubscription.

pub mod library;
pub mod onnxruntime;
pub mod tract;
mod transformer_io;

use super::{FeatureMap, ModelCard, OutputKind, Preprocess};
use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::hash::Hash;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};

/// What a backbone produced for one image.
#[derive(Debug, Clone, PartialEq)]
pub enum BackboneOutput {
    /// Local features, to be aggregated.
    FeatureMap(FeatureMap),
    /// A final global descriptor (the model includes its own aggregation).
    Descriptor(Vec<f32>),
}

/// A network that maps a batch of preprocessed images to per-image outputs.
pub trait Backbone: Send + Sync {
    /// How images must be prepared for this network.
    fn preprocess(&self) -> &Preprocess;
    /// Runs the network on `batch` images laid out as `N×3×H×W` in `input`.
    fn run(&self, input: &[f32], batch: usize) -> Result<Vec<BackboneOutput>>;
    /// A short name for logs and metrics.
    fn name(&self) -> &str;
    /// The engine that runs it.
    fn runtime(&self) -> RuntimeKind;
    /// Its intra-op threads.
    fn threads(&self) -> Threads;
    /// Prepares whatever a call with `batch` images needs (e.g. compiles a plan), so that
    /// timed runs measure inference and not set-up.
    fn warm_up(&self, _batch: usize) -> Result<()> {
        Ok(())
    }
}

/// The runtime asked for: on the command line (`--runtime`), in the serve configuration
/// (`runtime`) or in `VGLOC_RUNTIME`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RuntimeChoice {
    /// Always tract.
    Tract,
    /// Always onnxruntime; an error when its library cannot be opened.
    Onnxruntime,
    /// onnxruntime when its library is found, else tract.
    #[default]
    Auto,
}

impl std::str::FromStr for RuntimeChoice {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "tract" => Ok(RuntimeChoice::Tract),
            "onnxruntime" | "ort" => Ok(RuntimeChoice::Onnxruntime),
            "auto" => Ok(RuntimeChoice::Auto),
            other => bail!(
                "unknown runtime {other:?}: expected {}",
                crate::names::or_list(Self::ALL, Self::as_str)
            ),
        }
    }
}

// `FromStr` also takes `ort` and surrounding blanks (for `VGLOC_RUNTIME`); the flag takes
// these names only.
named_enum!(impl RuntimeChoice {
    Tract = "tract",
    Onnxruntime = "onnxruntime",
    Auto = "auto",
});

impl std::fmt::Display for RuntimeChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The runtime in use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RuntimeKind {
    /// tract-onnx, built in.
    Tract,
    /// The onnxruntime library.
    Onnxruntime,
}

impl RuntimeKind {
    /// `tract` or `onnxruntime`.
    pub fn name(self) -> &'static str {
        match self {
            RuntimeKind::Tract => "tract",
            RuntimeKind::Onnxruntime => "onnxruntime",
        }
    }
}

/// Intra-op threads of a backbone's runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Threads {
    /// Threads of a run while other runs are in flight.
    pub per_run: usize,
    /// Threads of a run that finds no other run in flight.
    pub solo: usize,
}

impl Threads {
    /// `n` threads for every run (`0`: all cores).
    pub fn fixed(n: usize) -> Self {
        let n = resolve(n);
        Threads {
            per_run: n,
            solo: n,
        }
    }

    /// A server of `concurrency` simultaneous extractions on `total` cores (`0`: all):
    /// `total / concurrency` threads each, and all `total` for a lone request.
    pub fn server(total: usize, concurrency: usize) -> Self {
        let total = resolve(total);
        Threads {
            per_run: (total / concurrency.max(1)).max(1),
            solo: total,
        }
    }
}

impl Default for Threads {
    /// One thread per run: the throughput layout of extraction over many images.
    fn default() -> Self {
        Threads::fixed(1)
    }
}

/// `n`, or the number of cores for 0.
pub fn resolve(n: usize) -> usize {
    if n > 0 {
        n
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }
}

/// Which runtime and how many threads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RuntimeOptions {
    /// The runtime asked for.
    pub choice: RuntimeChoice,
    /// Intra-op threads.
    pub threads: Threads,
}

/// Loads the ONNX model at `path` with `card` on the runtime `opts` asks for. `auto` falls
/// back to tract, saying how to get onnxruntime, when its library is not found.
pub fn load(path: &Path, card: ModelCard, opts: &RuntimeOptions) -> Result<Arc<dyn Backbone>> {
    let backbone: Arc<dyn Backbone> = match opts.choice {
        RuntimeChoice::Tract => {
            Arc::new(tract::TractBackbone::load_with(path, card, opts.threads)?)
        }
        RuntimeChoice::Onnxruntime => {
            let lib = library::open()?;
            Arc::new(onnxruntime::OrtBackbone::load(
                path,
                card,
                opts.threads,
                lib,
            )?)
        }
        RuntimeChoice::Auto => match library::open() {
            Ok(lib) => Arc::new(onnxruntime::OrtBackbone::load(
                path,
                card,
                opts.threads,
                lib,
            )?),
            Err(e) => {
                library::note_fallback(&e);
                Arc::new(tract::TractBackbone::load_with(path, card, opts.threads)?)
            }
        },
    };
    let t = backbone.threads();
    tracing::info!(
        model = backbone.name(),
        runtime = backbone.runtime().name(),
        threads_per_run = t.per_run,
        threads_solo = t.solo,
        "backbone loaded on {}",
        backbone.runtime().name()
    );
    Ok(backbone)
}

/// Checks that an output shape matches the declared output kind for `batch` images.
pub(crate) fn check_output_shape(
    dims: &[Option<usize>],
    batch: usize,
    kind: OutputKind,
) -> Result<()> {
    let expected = match kind {
        OutputKind::FeatureMap => 4,
        OutputKind::Descriptor => 2,
    };
    let shown: Vec<String> = dims
        .iter()
        .map(|d| d.map_or("?".into(), |v| v.to_string()))
        .collect();
    if dims.len() != expected || dims.iter().any(|d| d.is_none()) || dims[0] != Some(batch) {
        bail!(
            "output shape [{}] does not fit: expected {} for a batch of {batch}",
            shown.join(","),
            match kind {
                OutputKind::FeatureMap => "N×C×H×W (a feature map)",
                OutputKind::Descriptor => "N×D (a descriptor)",
            }
        );
    }
    if dims.contains(&Some(0)) {
        bail!("output shape [{}] is empty", shown.join(","));
    }
    Ok(())
}

/// Checks the input length of a run of `batch` images.
pub(crate) fn check_input(p: &Preprocess, input: &[f32], batch: usize) -> Result<()> {
    if batch == 0 || input.len() != batch * p.input_len() {
        bail!(
            "input has {} values, expected {batch}×3×{}×{}",
            input.len(),
            p.height,
            p.width
        );
    }
    Ok(())
}

/// Splits a whole batch's output of `shape` into per-image outputs.
pub(crate) fn split_outputs(
    shape: &[usize],
    data: &[f32],
    batch: usize,
    kind: OutputKind,
) -> Result<Vec<BackboneOutput>> {
    if data.iter().any(|v| !v.is_finite()) {
        bail!("model produced non-finite values (NaN or inf)");
    }
    let dims: Vec<Option<usize>> = shape.iter().map(|&d| Some(d)).collect();
    check_output_shape(&dims, batch, kind)?;
    let per = data.len() / batch;
    Ok(data
        .chunks(per)
        .map(|chunk| match kind {
            OutputKind::FeatureMap => BackboneOutput::FeatureMap(FeatureMap {
                channels: shape[1],
                height: shape[2],
                width: shape[3],
                data: chunk.to_vec(),
                token: None,
            }),
            OutputKind::Descriptor => BackboneOutput::Descriptor(chunk.to_vec()),
        })
        .collect())
}

/// Hands each feature map of `outs` its row of the class-token output
/// ([`crate::model::zoo::dinov2::CLS_OUTPUT`], `N×C` of `shape`), which SALAD's head uses.
pub(crate) fn attach_tokens(
    outs: Vec<BackboneOutput>,
    shape: &[usize],
    data: &[f32],
) -> Result<Vec<BackboneOutput>> {
    let n = outs.len();
    if shape.len() != 2 || shape[0] != n || data.len() != shape.iter().product::<usize>() {
        bail!("the class-token output has shape {shape:?}, expected [{n}, C]");
    }
    if data.iter().any(|v| !v.is_finite()) {
        bail!("model produced non-finite values (NaN or inf) in its class token");
    }
    let rows = data.chunks(shape[1].max(1));
    outs.into_iter()
        .zip(rows)
        .map(|(o, t)| match o {
            BackboneOutput::FeatureMap(m) => {
                Ok(BackboneOutput::FeatureMap(m.with_token(t.to_vec())?))
            }
            d => Ok(d),
        })
        .collect()
}

/// Runs in flight on one backbone; a run that starts alone gets the `solo` threads.
#[derive(Debug, Default)]
pub(crate) struct InFlight(AtomicUsize);

/// Held for the duration of one run.
pub(crate) struct RunSlot<'a>(&'a InFlight);

impl InFlight {
    /// Enters a run; returns its slot and its thread count.
    pub(crate) fn enter(&self, t: Threads) -> (RunSlot<'_>, usize) {
        let before = self.0.fetch_add(1, Ordering::AcqRel);
        (RunSlot(self), if before == 0 { t.solo } else { t.per_run })
    }
}

impl Drop for RunSlot<'_> {
    fn drop(&mut self) {
        self.0 .0.fetch_sub(1, Ordering::AcqRel);
    }
}

/// Reusable engines (tract thread pools, onnxruntime sessions) by key: a run takes one or
/// makes one, and gives it back, so concurrent runs never share one.
pub(crate) struct Stock<K, T> {
    items: Mutex<HashMap<K, Vec<T>>>,
}

impl<K: Eq + Hash + Copy, T> Stock<K, T> {
    pub(crate) fn new() -> Self {
        Stock {
            items: Mutex::new(HashMap::new()),
        }
    }

    /// One item of `key`, made with `make` when none is free.
    pub(crate) fn take(&self, key: K, make: impl FnOnce() -> Result<T>) -> Result<T> {
        let free = self
            .items
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get_mut(&key)
            .and_then(Vec::pop);
        match free {
            Some(t) => Ok(t),
            None => make(),
        }
    }

    /// Returns an item taken with [`Stock::take`].
    pub(crate) fn give(&self, key: K, item: T) {
        self.items
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .entry(key)
            .or_default()
            .push(item);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_shapes_are_checked_against_the_declared_kind() {
        assert!(check_output_shape(
            &[Some(2), Some(8), Some(3), Some(4)],
            2,
            OutputKind::FeatureMap
        )
        .is_ok());
        let e = check_output_shape(&[Some(2), Some(8)], 2, OutputKind::FeatureMap).unwrap_err();
        assert!(e.to_string().contains("N×C×H×W"), "{e}");
        assert!(check_output_shape(&[Some(1), Some(8)], 2, OutputKind::Descriptor).is_err());
        assert!(check_output_shape(&[Some(2), None], 2, OutputKind::Descriptor).is_err());
        assert!(check_output_shape(&[Some(2), Some(0)], 2, OutputKind::Descriptor).is_err());
    }

    #[test]
    fn runtime_choices_parse_and_print() {
        for c in [
            RuntimeChoice::Tract,
            RuntimeChoice::Onnxruntime,
            RuntimeChoice::Auto,
        ] {
            assert_eq!(c.to_string().parse::<RuntimeChoice>().unwrap(), c);
        }
        let e = "torch".parse::<RuntimeChoice>().unwrap_err().to_string();
        assert!(e.contains("tract, onnxruntime or auto"), "{e}");
    }

    #[test]
    fn a_lone_run_gets_the_solo_threads_and_concurrent_ones_their_share() {
        let t = Threads {
            per_run: 1,
            solo: 4,
        };
        let f = InFlight::default();
        let (a, na) = f.enter(t);
        let (_b, nb) = f.enter(t);
        assert_eq!((na, nb), (4, 1));
        drop(a);
        drop(_b);
        assert_eq!(f.enter(t).1, 4);
        assert_eq!(
            Threads::server(8, 4),
            Threads {
                per_run: 2,
                solo: 8
            }
        );
        assert_eq!(Threads::server(2, 8).per_run, 1);
    }
}
