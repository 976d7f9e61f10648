//! The model tests: the zoo's imports and builds, the runtimes (tract, onnxruntime), the whole-
//! clip video models and `bench extract`.
//!
//! One test binary for what were `tests/NAME.rs` files (issue 32): each module here is one of
//! them, under its old name, so `tests/common` and the library are linked once for all of them.
//! Filter one as before with `cargo test --release --test models NAME::`.

#[path = "../common/mod.rs"]
mod common;

mod bench_extract;
mod clip_models;
mod clip_runtime;
mod model_zoo;
mod runtime;
