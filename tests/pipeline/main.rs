//! The pipeline tests: the CLI end to end (index, eval, export, check, demo), the indexes, the
//! geotag rules, test-time methods, sequences and the corridor.
//!
//! One test binary for what were `tests/NAME.rs` files (issue 32): each module here is one of
//! them, under its old name (`transformer_sequences` was `clip_sequences`), so `tests/common`
//! and the library are linked once for all of them.
//! Filter one as before with `cargo test --release --test pipeline NAME::`.

#[path = "../common/mod.rs"]
mod common;

mod cli;
mod corridor;
mod corridor_phone;
mod crash_safe_writes;
mod demo;
mod eval_folders;
mod extract;
mod geo_prior;
mod geotag_rules;
mod index;
mod sequence;
mod test_time;
mod transformer_sequences;
