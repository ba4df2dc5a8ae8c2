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
#[cfg(feature = "world")]
mod world;

use std::process::Command;
use std::time::Duration;

/// Run `cmd` (at most `limit`): it must be refused with exit 1 and exactly
/// one `error: ` line, the last (under qemu-user tract may log its CPU
/// detection first), holding every `wants`. The error line.
fn refused_within(cmd: &mut Command, limit: Duration, wants: &[&str]) -> String {
    let (status, _, err) = support::run_with_limit(cmd, limit);
    let status = status.unwrap_or_else(|| panic!("still running after {limit:?}: {err}"));
    assert_eq!(status.code(), Some(1), "{err}");
    let errors: Vec<&str> = err.lines().filter(|l| l.starts_with("error: ")).collect();
    assert_eq!(errors.len(), 1, "not one error line: {err}");
    assert_eq!(err.lines().last(), Some(errors[0]), "{err}");
    for want in wants {
        assert!(errors[0].contains(want), "{want:?} not in {err}");
    }
    errors[0].to_string()
}
