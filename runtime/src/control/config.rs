//! The vehicle config: one table of limits, timeouts and guard settings.
//!
//! Owns [`VehicleConfig`], read from TOML at start (`deny_unknown_fields`:
//! a misspelt key is an error naming it; a value of the wrong type is an
//! error naming its key path, `limits.steer_max`) and validated: every
//! field has a range, documented on the field and in `runtime/vehicle.toml`,
//! and a value outside it is an error naming the field and the range.
//! Timeouts default from the DBC's cycle times: a message is stale after
//! `stale_periods` periods (10, as opendbc's "lagging" rule, without its 1 s
//! floor: at camera rate a second is too long to drive on an old speed).
//! Pure data after loading: no I/O here (the caller reads the file, at most
//! [`MAX_CONFIG_BYTES`]), and nothing here runs on the tick.
//!
//! The ranges bound what the guard can be told to do to a sane envelope:
//! rates are per tick (the guard limits the change from one tick's applied
//! command to the next), so a rate above the signal's whole span (2 for
//! steer, 1 for a pedal) is no limit and is refused, as are 0 and negative
//! rates; timeouts are at most 10 s (a deadline at most 1 s); a negative CCM
//! margin would turn the coherency check off and is refused.

use serde::Deserialize;

/// The largest config text [`VehicleConfig::parse`] takes, bytes (1 MiB;
/// the documented file is 2 KiB).
pub const MAX_CONFIG_BYTES: usize = 1024 * 1024;

/// A config value out of range, or TOML that does not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// Not TOML (the message gives line and column).
    #[error("vehicle config does not parse: {0}")]
    Parse(String),
    /// A key the config does not have, or a value of the wrong type.
    #[error("vehicle config `{field}`: {problem}")]
    Key {
        /// The key path (`limits.steer_max`, or the unknown key's).
        field: String,
        /// What is wrong, with the line.
        problem: String,
    },
    /// The text is longer than the loader takes.
    #[error("vehicle config is {bytes} bytes, more than the limit of {limit} bytes")]
    TooLarge {
        /// Bytes given.
        bytes: usize,
        /// [`MAX_CONFIG_BYTES`].
        limit: usize,
    },
    /// A value out of its range.
    #[error("vehicle config field `{field}`: {problem}")]
    Field {
        /// The field (`limits.steer_rate`).
        field: &'static str,
        /// What is wrong.
        problem: String,
    },
}

/// Output limits and rate limits, per tick.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// |steer| ≤ this; [0, 1].
    pub steer_max: f32,
    /// throttle ≤ this; [0, 1].
    pub throttle_max: f32,
    /// brake ≤ this; [0, 1].
    pub brake_max: f32,
    /// The CILRS rule: a pedal below this is 0, and never are both pedals
    /// above it; [0, 0.5].
    pub pedal_epsilon: f32,
    /// Largest steer change per tick; (0, 2] (2 is the full swing).
    pub steer_rate: f32,
    /// Largest throttle rise per tick (falls are not limited); (0, 1].
    pub throttle_rate: f32,
    /// Largest brake rise per tick (brake may rise fast); (0, 1].
    pub brake_rate: f32,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            steer_max: 1.0,
            throttle_max: 0.8,
            brake_max: 1.0,
            pedal_epsilon: 0.05,
            steer_rate: 0.15,
            throttle_rate: 0.1,
            brake_rate: 1.0,
        }
    }
}

/// Freshness of inputs and the tick deadline.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Timeouts {
    /// A CAN message is stale after this many of its cycle times; 1..=100.
    pub stale_periods: u32,
    /// Override of the speed timeout, ms: 0 (from the DBC) or 1..=10000.
    pub speed_ms: u32,
    /// Override of the navigation command timeout, ms: 0 (from the DBC) or
    /// 1..=10000.
    pub nav_ms: u32,
    /// Override of the driver-override message timeout, ms: 0 (from the
    /// DBC) or 1..=10000.
    pub overrides_ms: u32,
    /// A camera frame older than this is stale, ms; 1..=10000.
    pub camera_ms: u32,
    /// A tick longer than this overran its deadline, ms; 1..=1000.
    pub deadline_ms: u32,
}

impl Default for Timeouts {
    fn default() -> Self {
        Timeouts {
            stale_periods: 10,
            speed_ms: 0,
            nav_ms: 0,
            overrides_ms: 0,
            camera_ms: 250,
            deadline_ms: 100,
        }
    }
}

/// The guard's own behaviour.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GuardSettings {
    /// Ticks the policy must run before the guard may engage; 0..=1000.
    pub warmup_ticks: u32,
    /// Brake the soft-disable ramp aims for; [`Limits::pedal_epsilon`,
    /// `Limits::brake_max`].
    pub soft_disable_brake: f32,
    /// Brake rise per tick during soft disable; (0, 1].
    pub soft_disable_rate: f32,
    /// Ticks of soft disable before the guard latches fault (the ramp is
    /// also complete when the vehicle is still); 1..=1000.
    pub soft_disable_ticks: u32,
    /// A stop intention at or above this means "stop"; [0, 1].
    pub stop_threshold: f32,
    /// CCM check: "stop" and a predicted next speed above `speed − margin`
    /// (the commands would not slow the vehicle) is incoherent; [0, 10] m/s
    /// (a negative margin would turn the check off).
    pub ccm_margin: f32,
    /// Brake applied when the commands are incoherent; [0, 1].
    pub incoherent_brake: f32,
    /// The CCM check looks at stop intentions at or above this (stronger
    /// than `stop_threshold`: a soft intention while the car slows toward a
    /// light is coherent); [0, 1].
    pub coherency_threshold: f32,
    /// Ticks in a row the commands must be incoherent before the guard
    /// brakes (one tick of a transition is not a policy that will not
    /// stop); 1..=100.
    pub coherency_ticks: u32,
    /// Below this speed (m/s) the vehicle is still; (0, 5].
    pub still_speed: f32,
    /// Inertia: still for this long while stage 1 says go is flagged (s);
    /// (0, 600].
    pub inertia_seconds: f32,
    /// `state_from_applied`, which was here until 2026-12: present, it is
    /// refused naming `policy.state_from_applied`, where it is now.
    #[serde(rename = "state_from_applied", deserialize_with = "present")]
    pub moved_state_from_applied: bool,
}

/// True for a key that is there, whatever its value (a moved key).
fn present<'de, D: serde::Deserializer<'de>>(d: D) -> Result<bool, D::Error> {
    serde::de::IgnoredAny::deserialize(d).map(|_| true)
}

impl Default for GuardSettings {
    fn default() -> Self {
        GuardSettings {
            warmup_ticks: 3,
            soft_disable_brake: 0.5,
            soft_disable_rate: 0.1,
            soft_disable_ticks: 50,
            stop_threshold: 0.5,
            ccm_margin: 0.0,
            incoherent_brake: 0.3,
            coherency_threshold: 0.9,
            coherency_ticks: 3,
            still_speed: 0.1,
            inertia_seconds: 8.0,
            moved_state_from_applied: false,
        }
    }
}

/// Process memory.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Memory {
    /// Size of the fixed heap reserved at start by `statedrive run`, MiB:
    /// 1..=65536, or 0 for the system allocator.
    pub heap_mb: usize,
}

impl Default for Memory {
    fn default() -> Self {
        Memory { heap_mb: 256 }
    }
}

/// How the policy runs.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicySettings {
    /// Threads for tract's matrix products, 1..=16: 1 runs everything on
    /// the loop's thread; more start a pool of that many workers at start
    /// (pinned to the CPUs after `--cpu`, when it is given).
    pub threads: usize,
    /// Whether the state token carries the guarded (applied) controls of the
    /// previous tick (`true`, the default) or the policy's raw predictions.
    pub state_from_applied: bool,
}

impl Default for PolicySettings {
    fn default() -> Self {
        PolicySettings {
            threads: 1,
            state_from_applied: true,
        }
    }
}

/// The whole config.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleConfig {
    /// Process memory.
    pub memory: Memory,
    /// How the policy runs.
    pub policy: PolicySettings,
    /// Output and rate limits.
    pub limits: Limits,
    /// Freshness and deadline.
    pub timeouts: Timeouts,
    /// Guard behaviour.
    pub guard: GuardSettings,
}

/// A real value in `[lo, hi]` (`(lo, hi]` when `open_lo`), finite.
fn real(
    field: &'static str,
    v: f32,
    open_lo: bool,
    (lo, hi): (f32, f32),
    unit: &str,
) -> Result<(), ConfigError> {
    let above = if open_lo { v > lo } else { v >= lo };
    if v.is_finite() && above && v <= hi {
        return Ok(());
    }
    let open = if open_lo { "(" } else { "[" };
    Err(ConfigError::Field {
        field,
        problem: format!("{v} is outside {open}{lo}, {hi}]{unit}"),
    })
}

/// A whole number in `lo..=hi`, or 0 when `zero` says what 0 means.
fn whole(
    field: &'static str,
    v: u64,
    (lo, hi): (u64, u64),
    zero: Option<&str>,
) -> Result<(), ConfigError> {
    if (lo..=hi).contains(&v) || (v == 0 && zero.is_some()) {
        return Ok(());
    }
    Err(ConfigError::Field {
        field,
        problem: match zero {
            Some(z) => format!("{v} is outside {lo}..={hi} (or 0: {z})"),
            None => format!("{v} is outside {lo}..={hi}"),
        },
    })
}

/// The line (1-based) of a byte offset.
fn line_of(text: &str, at: usize) -> usize {
    text.as_bytes()
        .iter()
        .take(at)
        .filter(|&&b| b == b'\n')
        .count()
        + 1
}

impl VehicleConfig {
    /// Parse and validate TOML.
    pub fn parse(text: &str) -> Result<VehicleConfig, ConfigError> {
        if text.len() > MAX_CONFIG_BYTES {
            return Err(ConfigError::TooLarge {
                bytes: text.len(),
                limit: MAX_CONFIG_BYTES,
            });
        }
        let de = toml::Deserializer::parse(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        // serde_path_to_error: a type error names the key it is in.
        let c: VehicleConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let field = e.path().to_string();
            let inner = e.into_inner();
            let line = inner
                .span()
                .map(|s| format!(" (line {})", line_of(text, s.start)))
                .unwrap_or_default();
            ConfigError::Key {
                field,
                problem: format!("{}{line}", inner.message()),
            }
        })?;
        c.validate()?;
        Ok(c)
    }

    /// Every value in range (see each field's documentation).
    pub fn validate(&self) -> Result<(), ConfigError> {
        let per_tick = " per tick";
        let l = &self.limits;
        real("limits.steer_max", l.steer_max, false, (0.0, 1.0), "")?;
        real("limits.throttle_max", l.throttle_max, false, (0.0, 1.0), "")?;
        real("limits.brake_max", l.brake_max, false, (0.0, 1.0), "")?;
        real(
            "limits.pedal_epsilon",
            l.pedal_epsilon,
            false,
            (0.0, 0.5),
            "",
        )?;
        real(
            "limits.steer_rate",
            l.steer_rate,
            true,
            (0.0, 2.0),
            per_tick,
        )?;
        real(
            "limits.throttle_rate",
            l.throttle_rate,
            true,
            (0.0, 1.0),
            per_tick,
        )?;
        real(
            "limits.brake_rate",
            l.brake_rate,
            true,
            (0.0, 1.0),
            per_tick,
        )?;
        let g = &self.guard;
        if g.moved_state_from_applied {
            return Err(ConfigError::Field {
                field: "guard.state_from_applied",
                problem: "moved: it is `policy.state_from_applied` now (what the policy is fed, \
                          not what the guard does)"
                    .into(),
            });
        }
        whole(
            "guard.warmup_ticks",
            u64::from(g.warmup_ticks),
            (0, 1000),
            None,
        )?;
        real(
            "guard.soft_disable_brake",
            g.soft_disable_brake,
            false,
            (0.0, 1.0),
            "",
        )?;
        real(
            "guard.soft_disable_rate",
            g.soft_disable_rate,
            true,
            (0.0, 1.0),
            per_tick,
        )?;
        whole(
            "guard.soft_disable_ticks",
            u64::from(g.soft_disable_ticks),
            (1, 1000),
            None,
        )?;
        real(
            "guard.stop_threshold",
            g.stop_threshold,
            false,
            (0.0, 1.0),
            "",
        )?;
        real("guard.ccm_margin", g.ccm_margin, false, (0.0, 10.0), " m/s")?;
        real(
            "guard.incoherent_brake",
            g.incoherent_brake,
            false,
            (0.0, 1.0),
            "",
        )?;
        real(
            "guard.coherency_threshold",
            g.coherency_threshold,
            false,
            (0.0, 1.0),
            "",
        )?;
        whole(
            "guard.coherency_ticks",
            u64::from(g.coherency_ticks),
            (1, 100),
            None,
        )?;
        real("guard.still_speed", g.still_speed, true, (0.0, 5.0), " m/s")?;
        real(
            "guard.inertia_seconds",
            g.inertia_seconds,
            true,
            (0.0, 600.0),
            " s",
        )?;
        if g.soft_disable_brake < l.pedal_epsilon || g.soft_disable_brake > l.brake_max {
            return Err(ConfigError::Field {
                field: "guard.soft_disable_brake",
                problem: format!(
                    "{} must lie in [limits.pedal_epsilon, limits.brake_max] = [{}, {}]",
                    g.soft_disable_brake, l.pedal_epsilon, l.brake_max
                ),
            });
        }
        whole(
            "memory.heap_mb",
            self.memory.heap_mb as u64,
            (1, 65536),
            Some("the system allocator"),
        )?;
        whole("policy.threads", self.policy.threads as u64, (1, 16), None)?;
        let t = &self.timeouts;
        whole(
            "timeouts.stale_periods",
            u64::from(t.stale_periods),
            (1, 100),
            None,
        )?;
        for (field, v) in [
            ("timeouts.speed_ms", t.speed_ms),
            ("timeouts.nav_ms", t.nav_ms),
            ("timeouts.overrides_ms", t.overrides_ms),
        ] {
            whole(field, u64::from(v), (1, 10_000), Some("from the DBC"))?;
        }
        whole(
            "timeouts.camera_ms",
            u64::from(t.camera_ms),
            (1, 10_000),
            None,
        )?;
        whole(
            "timeouts.deadline_ms",
            u64::from(t.deadline_ms),
            (1, 1000),
            None,
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_an_empty_file_gives_them() {
        assert_eq!(VehicleConfig::parse("").unwrap(), VehicleConfig::default());
        let c = VehicleConfig::parse("[limits]\nsteer_rate = 0.05\n").unwrap();
        assert_eq!(c.limits.steer_rate, 0.05);
        assert_eq!(c.limits.throttle_max, 0.8);
    }

    #[test]
    fn the_shipped_file_documents_exactly_the_defaults() {
        let c = VehicleConfig::parse(include_str!("../../vehicle.toml")).unwrap();
        assert_eq!(c, VehicleConfig::default());
    }

    #[test]
    fn bad_values_name_the_field() {
        for (text, field) in [
            ("[limits]\nsteer_max = 1.5", "limits.steer_max"),
            ("[limits]\nbrake_rate = 0", "limits.brake_rate"),
            ("[guard]\nstop_threshold = -1", "guard.stop_threshold"),
            (
                "[guard]\nsoft_disable_brake = 0.01",
                "guard.soft_disable_brake",
            ),
            ("[timeouts]\ndeadline_ms = 0", "timeouts.deadline_ms"),
        ] {
            match VehicleConfig::parse(text) {
                Err(ConfigError::Field { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{text}: {other:?}"),
            }
        }
        let e = VehicleConfig::parse("[limits]\nsteer_mx = 1").unwrap_err();
        assert!(e.to_string().contains("steer_mx"), "{e}");
        // A moved key names where it went, whatever its value.
        for v in ["true", "false", "1"] {
            let e =
                VehicleConfig::parse(&format!("[guard]\nstate_from_applied = {v}")).unwrap_err();
            assert!(
                e.to_string().contains(
                    "`guard.state_from_applied`: moved: it is `policy.state_from_applied` now"
                ),
                "{e}"
            );
        }
        let c = VehicleConfig::parse("[policy]\nstate_from_applied = false").unwrap();
        assert!(!c.policy.state_from_applied);
    }

    #[test]
    fn every_field_is_range_checked_with_the_range_in_the_error() {
        for (text, field, problem) in [
            (
                "[timeouts]\ncamera_ms = 4294967295",
                "timeouts.camera_ms",
                "4294967295 is outside 1..=10000",
            ),
            (
                "[timeouts]\ndeadline_ms = 4294967295",
                "timeouts.deadline_ms",
                "is outside 1..=1000",
            ),
            (
                "[timeouts]\ndeadline_ms = 1001",
                "timeouts.deadline_ms",
                "1001 is outside 1..=1000",
            ),
            (
                "[timeouts]\nstale_periods = 101",
                "timeouts.stale_periods",
                "101 is outside 1..=100",
            ),
            (
                "[timeouts]\nstale_periods = 0",
                "timeouts.stale_periods",
                "0 is outside 1..=100",
            ),
            (
                "[timeouts]\nspeed_ms = 4294967295",
                "timeouts.speed_ms",
                "is outside 1..=10000 (or 0: from the DBC)",
            ),
            ("[timeouts]\nnav_ms = 10001", "timeouts.nav_ms", "1..=10000"),
            (
                "[timeouts]\noverrides_ms = 10001",
                "timeouts.overrides_ms",
                "1..=10000",
            ),
            (
                "[guard]\nccm_margin = -1e30",
                "guard.ccm_margin",
                "-1000000000000000000000000000000 is outside [0, 10] m/s",
            ),
            (
                "[guard]\nccm_margin = -0.5",
                "guard.ccm_margin",
                "[0, 10] m/s",
            ),
            (
                "[guard]\nccm_margin = 11",
                "guard.ccm_margin",
                "[0, 10] m/s",
            ),
            (
                "[limits]\nsteer_rate = 1e30",
                "limits.steer_rate",
                "is outside (0, 2] per tick",
            ),
            (
                "[limits]\nthrottle_rate = 1.5",
                "limits.throttle_rate",
                "1.5 is outside (0, 1] per tick",
            ),
            (
                "[limits]\nbrake_rate = 1e30",
                "limits.brake_rate",
                "(0, 1] per tick",
            ),
            (
                "[limits]\nbrake_rate = -1",
                "limits.brake_rate",
                "(0, 1] per tick",
            ),
            (
                "[limits]\npedal_epsilon = 0.9",
                "limits.pedal_epsilon",
                "0.9 is outside [0, 0.5]",
            ),
            (
                "[limits]\nsteer_max = nan",
                "limits.steer_max",
                "NaN is outside [0, 1]",
            ),
            (
                "[limits]\nsteer_max = inf",
                "limits.steer_max",
                "inf is outside [0, 1]",
            ),
            (
                "[guard]\nsoft_disable_rate = 1e30",
                "guard.soft_disable_rate",
                "(0, 1] per tick",
            ),
            (
                "[guard]\nsoft_disable_ticks = 0",
                "guard.soft_disable_ticks",
                "0 is outside 1..=1000",
            ),
            (
                "[guard]\nsoft_disable_ticks = 4294967295",
                "guard.soft_disable_ticks",
                "1..=1000",
            ),
            (
                "[guard]\nwarmup_ticks = 4294967295",
                "guard.warmup_ticks",
                "is outside 0..=1000",
            ),
            (
                "[guard]\nstill_speed = 1e30",
                "guard.still_speed",
                "is outside (0, 5] m/s",
            ),
            (
                "[guard]\nstill_speed = 0",
                "guard.still_speed",
                "(0, 5] m/s",
            ),
            (
                "[guard]\ninertia_seconds = 1e30",
                "guard.inertia_seconds",
                "is outside (0, 600] s",
            ),
            (
                "[memory]\nheap_mb = 65537",
                "memory.heap_mb",
                "65537 is outside 1..=65536 (or 0: the system allocator)",
            ),
            (
                "[memory]\nheap_mb = 18446744073709551615",
                "memory.heap_mb",
                "1..=65536",
            ),
            (
                "[policy]\nthreads = 0",
                "policy.threads",
                "0 is outside 1..=16",
            ),
            (
                "[policy]\nthreads = 17",
                "policy.threads",
                "17 is outside 1..=16",
            ),
        ] {
            match VehicleConfig::parse(text) {
                Err(ConfigError::Field {
                    field: f,
                    problem: p,
                }) => {
                    assert_eq!(f, field, "{text}");
                    assert!(
                        p.contains(problem),
                        "{text}: expected {problem:?}, got {p:?}"
                    );
                }
                other => panic!("{text}: {other:?}"),
            }
        }
        // The bounds themselves are in range; 0 keeps its meaning where it has one.
        for text in [
            "[timeouts]\ncamera_ms = 10000\ndeadline_ms = 1000\nstale_periods = 100\nspeed_ms = 0",
            "[guard]\nccm_margin = 10\nstill_speed = 5\ninertia_seconds = 600\nwarmup_ticks = 0",
            "[limits]\nsteer_rate = 2\nthrottle_rate = 1\nbrake_rate = 1",
            "[memory]\nheap_mb = 0",
            "[memory]\nheap_mb = 65536",
        ] {
            assert!(VehicleConfig::parse(text).is_ok(), "{text}");
        }
    }

    #[test]
    fn a_wrong_type_names_the_key_path() {
        for (text, field, problem) in [
            (
                "[limits]\nsteer_max = \"x\"",
                "limits.steer_max",
                "invalid type: string \"x\", expected f32 (line 2)",
            ),
            (
                "[timeouts]\ncamera_ms = -1",
                "timeouts.camera_ms",
                "expected u32 (line 2)",
            ),
            (
                "[timeouts]\n\ncamera_ms = 5000000000",
                "timeouts.camera_ms",
                "(line 3)",
            ),
            (
                "[policy]\nstate_from_applied = 1",
                "policy.state_from_applied",
                "expected a boolean",
            ),
            ("limits = 3", "limits", "expected struct Limits"),
        ] {
            match VehicleConfig::parse(text) {
                Err(ConfigError::Key {
                    field: f,
                    problem: p,
                }) => {
                    assert_eq!(f, field, "{text}");
                    assert!(
                        p.contains(problem),
                        "{text}: expected {problem:?}, got {p:?}"
                    );
                }
                other => panic!("{text}: {other:?}"),
            }
        }
        let e = VehicleConfig::parse("[limits]\nsteer_max = \"x\"").unwrap_err();
        assert!(
            e.to_string()
                .starts_with("vehicle config `limits.steer_max`: "),
            "{e}"
        );
        let big = format!("#{}", "x".repeat(MAX_CONFIG_BYTES));
        assert!(matches!(
            VehicleConfig::parse(&big),
            Err(ConfigError::TooLarge { .. })
        ));
    }
}
