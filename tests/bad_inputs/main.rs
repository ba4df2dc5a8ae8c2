//! The bad-inputs corpus: one case per class of hostile or careless input
//! (bundles, cameras, CAN databases and mappings, vehicle configs, process
//! signals, replays), each asserting the exact behaviour: which error line,
//! which guard fault, which exit code, what is on the bus. Large inputs are
//! generated at test time (sparse files, FIFOs, `/dev/zero`), never checked
//! in. The training side's cases are `tests/bad_inputs/test_export.py`.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

#[path = "../support/mod.rs"]
mod support;

mod bundle;
mod camera;
mod can;
mod config;
mod process;
mod replay;
