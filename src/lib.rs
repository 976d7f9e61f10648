//! vgloc: visual geo-localization by image retrieval.
//!
//! The pipeline, one module per stage:
//! [`dataset`] (geotagged images) → [`model`] (ONNX backbone run by tract or onnxruntime,
//! feature maps) → [`aggregate`] (GeM/MAC/SPoC/R-MAC/NetVLAD, PCA: global descriptors) →
//! [`index`] (descriptor databases behind one trait: in RAM or Milvus) → [`eval`]
//! (Recall@N). [`query`] ties the stages into the extraction pipeline (with the test-time
//! methods) used by the CLI, the service and [`train`] (triplet training of heads on cached
//! feature maps); [`synth`] generates the embedded synthetic city.

pub mod aggregate;
pub mod cli;
pub mod dataset;
pub mod eval;
pub mod index;
pub mod model;
pub mod query;
pub mod rng;
pub mod sequence;
pub mod server;
pub mod synth;
pub mod train;
