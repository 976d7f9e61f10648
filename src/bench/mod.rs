//! The benchmark harness behind `vgloc bench`: each submodule measures one part of the
//! pipeline and prints (or writes) its report. The CLI parses the command line and calls
//! these; the harness uses the library's stages (model, query, index, train, ...) and
//! never the CLI.
//!
//! - [`index`]: index types on `.npy` descriptors (QPS, recall, build time, memory),
//!   optionally against FAISS.
//! - [`extract`]: backbone inference speed on each runtime, optionally against Python
//!   onnxruntime.
//! - [`run`]: a grid of models × aggregators × PCA × index specs × test methods × datasets,
//!   written as JSON, CSV, Markdown and SVG figures.
//! - [`plot`]: recall against time from `index`'s JSON reports, drawn by the same SVG
//!   writer as `run`'s figures.
//! - [`store`]: the same descriptors in RAM and in Milvus.
//! - [`train`]: the training engine's cost per optimiser step and per described map.
//! - [`report`] and [`stream`]: the index benchmarks' report rows and their streamed
//!   database (and the resident-memory probes `train` also reads).

pub mod extract;
pub mod index;
pub mod plot;
mod positions;
pub mod report;
pub mod run;
pub mod store;
pub mod stream;
mod svg;
pub mod train;
