//! The model tests: the zoo's imports and builds, the runtimes (tract, onnxruntime), the
//! transformer backbones (ViT, CCT and the whole-clip TimeSformer) and `bench extract`.
//!
//! One test binary for what were `tests/NAME.rs` files (issue 32): each module here is one of
//! them, under its old name (`transformer_*` were `clip_*`), so `tests/common` and the
//! library are linked once for all of them.
//! Filter one as before with `cargo test --release --test models NAME::`.

#[path = "../common/mod.rs"]
mod common;

mod bench_extract;
mod head_parity;
mod input_fit;
mod method_parity;
mod model_zoo;
mod runtime;
mod transformer_models;
mod transformer_runtime;
