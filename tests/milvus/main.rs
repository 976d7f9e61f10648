//! The Milvus tests: the backend against a real Milvus Standalone (each skips, saying why,
//! without `VGLOC_TEST_MILVUS`).
//!
//! One test binary for what were `tests/NAME.rs` files (issue 32): each module here is one of
//! them, under its old name, so `tests/common` and the library are linked once for all of them.
//! Filter one as before with `cargo test --release --test milvus NAME::`.

#[path = "../common/mod.rs"]
mod common;

mod milvus;
mod milvus_recovery;
