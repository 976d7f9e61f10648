//! vgloc: visual geo-localization by image retrieval.
//!
//! The pipeline, one module per stage:
//! [`dataset`] (geotagged images) → [`model`] (ONNX backbone run by tract or onnxruntime,
//! feature maps) → [`aggregate`] (GeM, MAC, SPoC, R-MAC, NetVLAD, CRN, RRM, Conv-AP, MixVPR,
//! SALAD; PCA: global descriptors) →
//! [`index`] (descriptor databases behind one trait: in RAM or Milvus) → [`eval`]
//! (Recall@N). [`query`] ties the stages into the extraction pipeline (with the test-time
//! methods) used by the CLI, the service and [`train`] (triplet training of heads and
//! backbone tails); [`sequence`] matches sequences of frames (windows, sequence
//! descriptors and layers, their Recall@N); [`server`] is the HTTP service; [`bench`] is the
//! benchmark harness behind `vgloc bench`; [`cli`] parses the command line and calls them;
//! [`synth`] generates the embedded synthetic city; [`rng`] is the seeded generator they
//! share; [`trainable`] is what every trainable layer shares (named parameters, their
//! layout in one vector, the training graph's variables), below the stages that define
//! them; and [`names`] the `named_enum!` macro that gives each enum of names (aggregators,
//! modes, formats) one set of names for serde, parsing and the command line.

/// `print!` that returns the write error instead of panicking when stdout is closed
/// (`vgloc eval ... | head`); `main` ends quietly on a broken pipe. Defined before the
/// modules so that the CLI and the benchmark harness both see it.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($arg)*)
    }};
}

/// `println!` likewise.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}

#[macro_use]
pub mod names;

pub mod aggregate;
pub mod bench;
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
pub mod trainable;
