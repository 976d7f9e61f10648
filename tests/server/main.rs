//! The service's tests: `vgloc serve` (in-process and as a child process) over real HTTP.
//!
//! One test binary for what were `tests/NAME.rs` files (issue 32): each module here is one of
//! them, under its old name, so `tests/common` and the library are linked once for all of them.
//! Filter one as before with `cargo test --release --test server NAME::`.

#[path = "../common/mod.rs"]
mod common;

mod scan_bombs;
mod server;
mod server_admin;
mod server_admin_add;
mod server_budget;
mod server_connections;
mod server_errors;
mod server_geo;
mod server_hardening;
mod server_imported;
mod server_lifecycle;
mod server_limits;
mod server_public_paths;
mod server_search;
mod server_seq;
mod server_snapshot_reads;
mod server_test_method;
mod server_ui;
