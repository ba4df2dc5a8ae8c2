//! The inference backend's interface: one camera frame and the vehicle state
//! in, the commanded branch's stop signals, controls and attention maps out.
//!
//! Owns the [`Policy`] trait and its plain-data input and output types, so the
//! control loop can run on the tract backend ([`crate::model::tract_policy`]), on a
//! scripted policy in tests, or in benches without I/O. Implementations write
//! into a caller's [`PolicyOutput`] (fixed arrays, no allocation by the
//! caller's side) and return errors rather than panic.

use core::time::Duration;

use crate::model::contract::{Command, STATE_LEN, STATE_ORDER, STOP_LEN, TOKENS};
use crate::model::preprocess::{Frame, PreprocessError};

/// The state token's four scalars: the vehicle speed now and the controls
/// applied at the previous tick (the paper's t − 1).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VehicleState {
    /// Forward speed, m/s.
    pub speed: f32,
    /// Steer applied at t − 1, [−1, 1].
    pub steer: f32,
    /// Throttle applied at t − 1, [0, 1].
    pub throttle: f32,
    /// Brake applied at t − 1, [0, 1].
    pub brake: f32,
}

impl VehicleState {
    /// In the bundle's state order: speed, steer, throttle, brake.
    pub const fn to_array(self) -> [f32; STATE_LEN] {
        [self.speed, self.steer, self.throttle, self.brake]
    }

    /// The state, or the first non-finite field as an error. Finite values
    /// outside their usual range are passed on as they are: the model sees
    /// what the vehicle reports, and the guard judges the result.
    pub fn check_finite(self) -> Result<VehicleState, PolicyError> {
        for (field, value) in STATE_ORDER.into_iter().zip(self.to_array()) {
            if !value.is_finite() {
                return Err(PolicyError::NonFiniteState { field, value });
            }
        }
        Ok(self)
    }
}

/// One frame's input.
#[derive(Debug, Clone, Copy)]
pub struct PolicyInput<'a> {
    /// The camera frame, RGB24 at the camera's size.
    pub frame: Frame<'a>,
    /// The state token.
    pub state: VehicleState,
    /// The branch to run.
    pub command: Command,
}

/// Wall time of each part of one step (telemetry only).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PartTimings {
    /// Crop, resize, scale.
    pub preprocess: Duration,
    /// Backbone.
    pub backbone: Duration,
    /// Stage 1 of the commanded branch.
    pub stage1: Duration,
    /// Stage 2 of the commanded branch.
    pub stage2: Duration,
}

impl PartTimings {
    /// Sum of the parts.
    pub fn total(&self) -> Duration {
        self.preprocess + self.backbone + self.stage1 + self.stage2
    }
}

/// One frame's raw output (before the guard).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PolicyOutput {
    /// Stop intentions: traffic light, pedestrian, vehicle (1 = stop).
    pub stop: [f32; STOP_LEN],
    /// Steer, [−1, 1].
    pub steer: f32,
    /// Throttle, [0, 1].
    pub throttle: f32,
    /// Brake, [0, 1].
    pub brake: f32,
    /// Stage 1's state-token attention over the 72 visual tokens.
    pub attention1: [f32; TOKENS],
    /// Stage 2's state-token attention over the 72 visual tokens.
    pub attention2: [f32; TOKENS],
    /// Time per part.
    pub timings: PartTimings,
}

impl Default for PolicyOutput {
    fn default() -> Self {
        PolicyOutput {
            stop: [0.0; STOP_LEN],
            steer: 0.0,
            throttle: 0.0,
            brake: 0.0,
            attention1: [0.0; TOKENS],
            attention2: [0.0; TOKENS],
            timings: PartTimings::default(),
        }
    }
}

/// Why a policy step failed.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The frame could not be preprocessed.
    #[error(transparent)]
    Frame(#[from] PreprocessError),
    /// The bundle has no branch for this command.
    #[error("the bundle has no branch for command {0}")]
    MissingBranch(Command),
    /// A state value is NaN or infinite (rule: refused, never fed to the model).
    #[error("state value `{field}` is not finite ({value})")]
    NonFiniteState {
        /// `speed`, `steer`, `throttle` or `brake`.
        field: &'static str,
        /// The value.
        value: f32,
    },
    /// The inference engine failed on a part.
    #[error("{part}: inference failed: {message}")]
    Engine {
        /// The bundle file.
        part: String,
        /// The engine's message.
        message: String,
    },
}

/// An inference backend for the agent.
pub trait Policy {
    /// Run the commanded branch on one frame, writing every output into `out`.
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError>;

    /// The CCM: predicted speed at t + 1 (m/s) for these controls at speed `speed`.
    fn next_speed(
        &mut self,
        steer: f32,
        throttle: f32,
        brake: f32,
        speed: f32,
    ) -> Result<f32, PolicyError>;

    /// Whether the policy has a branch for `command`.
    fn has_branch(&self, command: Command) -> bool;
}

/// The scripted policy of hardware-in-the-loop runs (`statedrive run
/// --policy scripted:THROTTLE`): always go, at `throttle`, with a steer per
/// branch so that the branch that ran shows on the bus.
pub fn scripted_by_branch(
    throttle: f32,
) -> ScriptedPolicy<impl FnMut(&PolicyInput<'_>) -> PolicyOutput> {
    ScriptedPolicy::new(move |input: &PolicyInput<'_>| PolicyOutput {
        throttle,
        steer: branch_steer(input.command),
        ..PolicyOutput::default()
    })
}

/// The steer [`scripted_by_branch`] answers a branch with: follow lane 0,
/// left −0.1, right 0.1, straight 0.05.
pub const fn branch_steer(command: Command) -> f32 {
    match command {
        Command::FollowLane => 0.0,
        Command::Left => -0.1,
        Command::Right => 0.1,
        Command::Straight => 0.05,
    }
}

/// The CCM of policies without a model: a point mass,
/// `v + (3.5·throttle − 7·brake)·dt` with `dt` = 0.1 s, floored at 0.
pub fn point_mass_next_speed(throttle: f32, brake: f32, speed: f32) -> f32 {
    (speed + (3.5 * throttle - 7.0 * brake) * 0.1).max(0.0)
}

/// A policy whose outputs come from a function: for tests, soaks and
/// benches of the control loop without a model. Its CCM is
/// [`point_mass_next_speed`].
pub struct ScriptedPolicy<F> {
    script: F,
    branches: [bool; 4],
}

impl<F: FnMut(&PolicyInput<'_>) -> PolicyOutput> ScriptedPolicy<F> {
    /// A policy with every branch, answering with `script`.
    pub fn new(script: F) -> Self {
        ScriptedPolicy {
            script,
            branches: [true; 4],
        }
    }

    /// The same without a branch for `command`.
    pub fn without(mut self, command: Command) -> Self {
        self.branches[command.index()] = false;
        self
    }
}

impl<F: FnMut(&PolicyInput<'_>) -> PolicyOutput> Policy for ScriptedPolicy<F> {
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        if !self.has_branch(input.command) {
            return Err(PolicyError::MissingBranch(input.command));
        }
        *out = (self.script)(input);
        Ok(())
    }

    fn next_speed(
        &mut self,
        _steer: f32,
        throttle: f32,
        brake: f32,
        speed: f32,
    ) -> Result<f32, PolicyError> {
        Ok(point_mass_next_speed(throttle, brake, speed))
    }

    fn has_branch(&self, command: Command) -> bool {
        self.branches[command.index()]
    }
}

/// A policy lent to a runtime: one loaded policy drives runtime after
/// runtime (the closed-loop benchmark's episodes) without being loaded again.
impl<P: Policy + ?Sized> Policy for &mut P {
    fn step(&mut self, input: &PolicyInput<'_>, out: &mut PolicyOutput) -> Result<(), PolicyError> {
        (**self).step(input, out)
    }

    fn next_speed(
        &mut self,
        steer: f32,
        throttle: f32,
        brake: f32,
        speed: f32,
    ) -> Result<f32, PolicyError> {
        (**self).next_speed(steer, throttle, brake, speed)
    }

    fn has_branch(&self, command: Command) -> bool {
        (**self).has_branch(command)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_state_is_refused_naming_the_field() {
        let ok = VehicleState {
            speed: 3.0,
            ..VehicleState::default()
        };
        assert!(ok.check_finite().is_ok());
        for (i, field) in STATE_ORDER.into_iter().enumerate() {
            for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
                let mut a = ok.to_array();
                a[i] = bad;
                let s = VehicleState {
                    speed: a[0],
                    steer: a[1],
                    throttle: a[2],
                    brake: a[3],
                };
                match s.check_finite() {
                    Err(PolicyError::NonFiniteState { field: f, .. }) => assert_eq!(f, field),
                    other => panic!("{field}={bad}: {other:?}"),
                }
            }
        }
    }
}
