//! Bad inputs: vehicle configs. Values at the type's extremes (timeouts of
//! `u32::MAX` ms, a CCM margin of −1e30 that turns the check off, rates of
//! 1e30 that are no limit), values of the wrong type, and files that are
//! devices or too large: each refused by `statedrive replay --config`
//! before the bundle is opened, with one error line naming the field and
//! its range.

use std::time::Duration;

use crate::support::{self, scratch, statedrive};

/// `statedrive replay` with this config must be refused, with one error
/// line holding every `wants`, before anything else is opened or written.
fn refused(name: &str, text: &str, wants: &[&str]) {
    let cfg = scratch().join(name);
    std::fs::write(&cfg, text).unwrap();
    refused_path(&cfg, wants, name);
}

fn refused_path(cfg: &std::path::Path, wants: &[&str], name: &str) {
    let out = scratch().join(format!("replay-{name}"));
    let limit = Duration::from_secs(20);
    let (status, stdout, err) = support::run_with_limit(
        statedrive()
            .args([
                "replay",
                "--bundle",
                "/nonexistent",
                "--episode",
                "/nonexistent",
            ])
            .arg("--out")
            .arg(&out)
            .arg("--config")
            .arg(cfg),
        limit,
    );
    let status = status.unwrap_or_else(|| panic!("{name}: still running after {limit:?}"));
    assert_eq!(status.code(), Some(1), "{name}: {stdout} {err}");
    assert_eq!(err.lines().count(), 1, "{name}: not one line: {err}");
    assert!(err.starts_with("error: "), "{err}");
    for want in wants {
        assert!(err.contains(want), "{name}: {want:?} not in {err}");
    }
    assert!(!out.exists(), "{name}: wrote {}", out.display());
}

#[test]
fn values_at_the_types_extremes_are_refused_with_their_range() {
    for (name, text, wants) in [
        (
            "camera-u32-max.toml",
            "[timeouts]\ncamera_ms = 4294967295\n",
            &["timeouts.camera_ms", "4294967295 is outside 1..=10000"][..],
        ),
        (
            "deadline-u32-max.toml",
            "[timeouts]\ndeadline_ms = 4294967295\n",
            &["timeouts.deadline_ms", "is outside 1..=1000"][..],
        ),
        (
            "speed-timeout-u32-max.toml",
            "[timeouts]\nspeed_ms = 4294967295\n",
            &["timeouts.speed_ms", "1..=10000 (or 0: from the DBC)"][..],
        ),
        (
            "stale-periods.toml",
            "[timeouts]\nstale_periods = 4294967295\n",
            &["timeouts.stale_periods", "1..=100"][..],
        ),
        (
            "ccm-off.toml",
            "[guard]\nccm_margin = -1e30\n",
            &["guard.ccm_margin", "is outside [0, 10] m/s"][..],
        ),
        (
            "steer-rate.toml",
            "[limits]\nsteer_rate = 1e30\n",
            &["limits.steer_rate", "is outside (0, 2] per tick"][..],
        ),
        (
            "brake-rate.toml",
            "[limits]\nbrake_rate = 1e30\n",
            &["limits.brake_rate", "is outside (0, 1] per tick"][..],
        ),
        (
            "still-speed.toml",
            "[guard]\nstill_speed = 1e30\n",
            &["guard.still_speed", "(0, 5] m/s"][..],
        ),
        (
            "inertia.toml",
            "[guard]\ninertia_seconds = 1e30\n",
            &["guard.inertia_seconds", "(0, 600] s"][..],
        ),
        (
            "heap.toml",
            "[memory]\nheap_mb = 1000000\n",
            &["memory.heap_mb", "1..=65536 (or 0: the system allocator)"][..],
        ),
    ] {
        refused(name, text, wants);
    }
}

#[test]
fn a_value_of_the_wrong_type_names_its_key_path() {
    refused(
        "steer-max-string.toml",
        "[limits]\nsteer_max = \"x\"\n",
        &[
            "vehicle config `limits.steer_max`",
            "invalid type: string \"x\", expected f32 (line 2)",
        ],
    );
    refused(
        "camera-negative.toml",
        "# comment\n[timeouts]\ncamera_ms = -1\n",
        &["vehicle config `timeouts.camera_ms`", "(line 3)"],
    );
    refused(
        "unknown-key.toml",
        "[limits]\nsteer_mx = 1\n",
        &[
            "vehicle config `limits.steer_mx`",
            "unknown field `steer_mx`, expected one of `steer_max`",
        ],
    );
}

#[test]
fn a_config_that_is_a_device_or_too_large_is_not_read() {
    refused_path(
        std::path::Path::new("/dev/zero"),
        &["/dev/zero: not a regular file"],
        "dev-zero",
    );
    let big = scratch().join("big.toml");
    std::fs::File::create(&big)
        .unwrap()
        .set_len(2 * 1024 * 1024)
        .unwrap();
    refused_path(&big, &["big.toml", "2097152 bytes"], "big");
}

#[test]
fn a_key_that_moved_is_refused_naming_where_it_is_now() {
    refused(
        "moved-state-from-applied.toml",
        "[guard]\nstate_from_applied = false\n",
        &[
            "`guard.state_from_applied`",
            "it is `policy.state_from_applied` now",
        ],
    );
}
