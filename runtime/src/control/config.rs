//! The vehicle config: one table of limits, timeouts and guard settings.
//!
//! Owns [`VehicleConfig`], read from TOML at start (`deny_unknown_fields`:
//! a misspelt key is an error naming it) and validated (every value in
//! range, or an error naming the field). Timeouts default from the DBC's
//! cycle times: a message is stale after `stale_periods` periods (10, as
//! opendbc's "lagging" rule, without its 1 s floor: at camera rate a second
//! is too long to drive on an old speed). Pure data after loading; nothing
//! here runs on the tick.

use serde::Deserialize;

/// A config value out of range, or TOML that does not parse.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// Not TOML, or an unknown key (the message gives line and key).
    #[error("vehicle config does not parse: {0}")]
    Parse(String),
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
    /// |steer| ≤ this (≤ 1).
    pub steer_max: f32,
    /// throttle ≤ this (≤ 1).
    pub throttle_max: f32,
    /// brake ≤ this (≤ 1).
    pub brake_max: f32,
    /// The CILRS rule: a pedal below this is 0, and never are both pedals above it.
    pub pedal_epsilon: f32,
    /// Largest steer change per tick.
    pub steer_rate: f32,
    /// Largest throttle rise per tick (falls are not limited).
    pub throttle_rate: f32,
    /// Largest brake rise per tick (brake may rise fast).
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
    /// A CAN message is stale after this many of its cycle times.
    pub stale_periods: u32,
    /// Override of the speed timeout, ms (0 = from the DBC).
    pub speed_ms: u32,
    /// Override of the navigation command timeout, ms (0 = from the DBC).
    pub nav_ms: u32,
    /// Override of the driver-override message timeout, ms (0 = from the DBC).
    pub overrides_ms: u32,
    /// A camera frame older than this is stale, ms.
    pub camera_ms: u32,
    /// A tick longer than this overran its deadline, ms.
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
    /// Ticks the policy must run before the guard may engage.
    pub warmup_ticks: u32,
    /// Brake the soft-disable ramp aims for.
    pub soft_disable_brake: f32,
    /// Brake rise per tick during soft disable.
    pub soft_disable_rate: f32,
    /// Ticks of soft disable before the guard latches fault (the ramp is
    /// also complete when the vehicle is still).
    pub soft_disable_ticks: u32,
    /// A stop intention at or above this means "stop".
    pub stop_threshold: f32,
    /// CCM check: "stop" and a predicted next speed above `speed − margin`
    /// (the commands would not slow the vehicle) is incoherent.
    pub ccm_margin: f32,
    /// Brake applied when the commands are incoherent.
    pub incoherent_brake: f32,
    /// Below this speed (m/s) the vehicle is still.
    pub still_speed: f32,
    /// Inertia: still for this long while stage 1 says go is flagged (s).
    pub inertia_seconds: f32,
    /// Whether the state token carries the guarded (applied) controls of the
    /// previous tick (`true`, the default) or the policy's raw predictions.
    pub state_from_applied: bool,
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
            still_speed: 0.1,
            inertia_seconds: 8.0,
            state_from_applied: true,
        }
    }
}

/// Process memory.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Memory {
    /// Size of the fixed heap reserved at start by `statedrive run`, MiB
    /// (0: the system allocator).
    pub heap_mb: usize,
}

impl Default for Memory {
    fn default() -> Self {
        Memory { heap_mb: 256 }
    }
}

/// The whole config.
#[derive(Debug, Clone, Copy, PartialEq, Default, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VehicleConfig {
    /// Process memory.
    pub memory: Memory,
    /// Output and rate limits.
    pub limits: Limits,
    /// Freshness and deadline.
    pub timeouts: Timeouts,
    /// Guard behaviour.
    pub guard: GuardSettings,
}

fn unit(field: &'static str, v: f32) -> Result<(), ConfigError> {
    if v.is_finite() && (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(ConfigError::Field {
            field,
            problem: format!("{v} is outside [0, 1]"),
        })
    }
}

fn positive(field: &'static str, v: f32) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ConfigError::Field {
            field,
            problem: format!("{v} must be a positive number"),
        })
    }
}

impl VehicleConfig {
    /// Parse and validate TOML.
    pub fn parse(text: &str) -> Result<VehicleConfig, ConfigError> {
        let c: VehicleConfig =
            toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        c.validate()?;
        Ok(c)
    }

    /// Every value in range.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let l = &self.limits;
        unit("limits.steer_max", l.steer_max)?;
        unit("limits.throttle_max", l.throttle_max)?;
        unit("limits.brake_max", l.brake_max)?;
        unit("limits.pedal_epsilon", l.pedal_epsilon)?;
        positive("limits.steer_rate", l.steer_rate)?;
        positive("limits.throttle_rate", l.throttle_rate)?;
        positive("limits.brake_rate", l.brake_rate)?;
        let g = &self.guard;
        unit("guard.soft_disable_brake", g.soft_disable_brake)?;
        positive("guard.soft_disable_rate", g.soft_disable_rate)?;
        unit("guard.stop_threshold", g.stop_threshold)?;
        unit("guard.incoherent_brake", g.incoherent_brake)?;
        positive("guard.still_speed", g.still_speed)?;
        positive("guard.inertia_seconds", g.inertia_seconds)?;
        if !g.ccm_margin.is_finite() {
            return Err(ConfigError::Field {
                field: "guard.ccm_margin",
                problem: "not finite".into(),
            });
        }
        if g.soft_disable_brake < l.pedal_epsilon || g.soft_disable_brake > l.brake_max {
            return Err(ConfigError::Field {
                field: "guard.soft_disable_brake",
                problem: format!(
                    "{} must lie in [limits.pedal_epsilon, limits.brake_max]",
                    g.soft_disable_brake
                ),
            });
        }
        if self.memory.heap_mb > 64 * 1024 {
            return Err(ConfigError::Field {
                field: "memory.heap_mb",
                problem: format!("{} MiB is more than 64 GiB", self.memory.heap_mb),
            });
        }
        let t = &self.timeouts;
        for (field, v) in [
            ("timeouts.stale_periods", t.stale_periods),
            ("timeouts.camera_ms", t.camera_ms),
            ("timeouts.deadline_ms", t.deadline_ms),
        ] {
            if v == 0 {
                return Err(ConfigError::Field {
                    field,
                    problem: "must be positive".into(),
                });
            }
        }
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
    }
}
