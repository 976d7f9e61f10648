//! The training tests: `vgloc train`, its heads, augmentation, fine-tuning and sequence training.
//!
//! One test binary for what were `tests/NAME.rs` files (issue 32): each module here is one of
//! them, under its old name, so `tests/common` and the library are linked once for all of them.
//! Filter one as before with `cargo test --release --test train NAME::`.

#[path = "../common/mod.rs"]
mod common;

mod train;
mod train_augment;
mod train_finetune;
mod train_heads;
mod train_salad_token;
mod train_seq;
