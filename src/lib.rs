//! vgloc: visual geo-localization by image retrieval.
//!
//! The pipeline, one module per stage:
//! [`dataset`] (geotagged images) → [`model`] (ONNX backbone run by tract, feature maps) →
//! [`aggregate`] (GeM/MAC/SPoC/R-MAC/NetVLAD, PCA: global descriptors) → [`index`]
//! (descriptor database and search) → [`eval`] (Recall@N). [`query`] ties the stages
//! into the extraction pipeline used by the CLI and the service; [`synth`] generates the
//! embedded synthetic city.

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
