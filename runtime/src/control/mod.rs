//! The control core: one camera frame, the vehicle's latest inputs and the
//! time in; the guarded command out. `Controller::step(&inputs, &tick, now)`.
//!
//! Owns the tick: input health from receive times (speed, navigation command
//! and every override signal against timeouts resolved at construction,
//! rejected frames since the last tick, the camera frame's age, the previous
//! tick's deadline), the state token, the policy call (only the commanded
//! branch) and the CCM, and the guard, with [`guard`] (the state machine and
//! the only maker of the command the TX path accepts), [`config`] (the
//! vehicle config) and [`clock`] (the clocks a loop reads; the core reads
//! none). The core knows nothing of CAN: the edge that decodes frames
//! ([`crate::io::can`]) hands it [`VehicleInputs`], values with their
//! receive times. Time is passed in (µs on the loop's clock); the core does
//! no I/O, allocates nothing per tick and never panics: every failure
//! becomes a guard fault with a reason.
//!
//! **State token** (our reading of the paper's "speed, steer, throttle,
//! brake at t − 1"): the vehicle speed now, from CAN, and the controls
//! *applied* at the previous tick (the guard's output), so the policy sees
//! what the vehicle actually did. `policy.state_from_applied = false` feeds
//! the policy's own previous raw predictions instead.

pub mod clock;
pub mod config;
pub mod guard;

use crate::control::config::VehicleConfig;
use crate::control::guard::{Faults, Guard, GuardInputs, GuardOutput, RawOutput};
use crate::model::contract::Command;
use crate::model::policy::{Policy, PolicyInput, PolicyOutput, VehicleState};
use crate::model::preprocess::Frame;

/// A value and when it was received (µs on the loop's clock).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped<T> {
    /// The value.
    pub value: T,
    /// Receive time, µs.
    pub at_us: u64,
}

/// The vehicle's inputs as the control core needs them: the newest accepted
/// value of each, with its receive time (`None` until one arrived).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VehicleInputs {
    /// Forward speed, m/s.
    pub speed: Option<Stamped<f32>>,
    /// Navigation command as a CARLA code (2–5), `None` inside for a value
    /// the vehicle's mapping does not know.
    pub nav: Option<Stamped<Option<u8>>>,
    /// Driver overrides: brake pedal, accelerator, steering (each carried by
    /// its own message, or sharing one).
    pub overrides: [Option<Stamped<bool>>; 3],
    /// The engage and disengage inputs' last values (when the mapping binds
    /// them): requests are their edges, taken by the RX store.
    pub controls: [Option<Stamped<bool>>; 2],
    /// Frames rejected since start (any reason): a rise is a fault.
    pub rejected: u64,
}

impl VehicleInputs {
    /// Whether the driver overrides (any override signal last read as active).
    pub fn driver_override(&self) -> bool {
        self.overrides.iter().flatten().any(|o| o.value)
    }
}

/// The timeouts of every input, µs, resolved at start (for CAN inputs from
/// the DBC's cycle times and the config: see [`crate::io::can::RxStore`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InputTimeouts {
    /// Vehicle speed.
    pub speed_us: u64,
    /// Navigation command.
    pub nav_us: u64,
    /// Each override signal, in [`VehicleInputs::overrides`] order.
    pub overrides_us: [u64; 3],
    /// The engage and disengage inputs, when bound ([`VehicleInputs::controls`]):
    /// a bound one gone stale is an `overrides_stale` fault (the driver's
    /// inputs are not heard).
    pub controls_us: [Option<u64>; 2],
    /// A camera frame older than this is stale.
    pub camera_us: u64,
    /// A tick longer than this overran its deadline.
    pub deadline_us: u64,
}

/// One tick's input.
#[derive(Debug, Clone, Copy)]
pub struct TickInput<'a> {
    /// The camera frame.
    pub frame: Frame<'a>,
    /// Its sequence number (gaps are counted).
    pub frame_seq: u64,
    /// When it was captured, µs on the loop's clock.
    pub frame_at_us: u64,
    /// Somebody asks to engage this tick.
    pub engage_request: bool,
    /// The vehicle asks to disengage this tick.
    pub disengage_request: bool,
    /// Faults the I/O edges saw since the last tick (bus errors, camera
    /// source errors), added to the health check's.
    pub io_faults: Faults,
}

/// One tick's result.
#[derive(Debug, Clone, Copy)]
pub struct TickOutput {
    /// The guard's decision, with the command to send.
    pub guard: GuardOutput,
    /// The policy's outputs, if it ran.
    pub policy: Option<PolicyOutput>,
    /// The CCM's prediction for the raw controls.
    pub ccm_next_speed: Option<f32>,
    /// The branch that ran.
    pub command: Command,
    /// The state token fed to the policy.
    pub state: VehicleState,
    /// Health faults before the policy's own.
    pub health: Faults,
}

/// The control loop's state across ticks, with its policy.
pub struct Controller<P: Policy> {
    policy: P,
    guard: Guard,
    cfg: VehicleConfig,
    timeouts: InputTimeouts,
    policy_ticks: u64,
    last_raw: VehicleState,
    last_seq: Option<u64>,
    rejects_seen: u64,
    overrun_pending: bool,
    out: PolicyOutput,
    /// Camera frames missing between ticks (sequence gaps).
    pub frame_gaps: u64,
    /// Ticks that overran their deadline.
    pub deadline_misses: u32,
    /// Ticks run.
    pub ticks: u64,
}

fn fresh<T>(s: Option<Stamped<T>>, now: u64, timeout: u64) -> bool {
    s.is_some_and(|s| now.saturating_sub(s.at_us) <= timeout)
}

impl<P: Policy> Controller<P> {
    /// A controller for this policy and config, with these input timeouts.
    pub fn new(policy: P, cfg: VehicleConfig, timeouts: InputTimeouts) -> Controller<P> {
        Controller {
            policy,
            guard: Guard::new(cfg),
            cfg,
            timeouts,
            policy_ticks: 0,
            last_raw: VehicleState::default(),
            last_seq: None,
            rejects_seen: 0,
            overrun_pending: false,
            out: PolicyOutput::default(),
            frame_gaps: 0,
            deadline_misses: 0,
            ticks: 0,
        }
    }

    /// The policy (to inspect it in tests).
    pub fn policy(&self) -> &P {
        &self.policy
    }

    /// The input timeouts it checks.
    pub fn timeouts(&self) -> &InputTimeouts {
        &self.timeouts
    }

    /// The guard's current state.
    pub fn mode(&self) -> crate::control::guard::Mode {
        self.guard.mode()
    }

    /// Input health at `now`.
    fn health(
        &mut self,
        inputs: &VehicleInputs,
        tick: &TickInput<'_>,
        now: u64,
    ) -> (Faults, Option<Command>) {
        let mut f = tick.io_faults;
        let t = self.timeouts;
        if !fresh(inputs.speed, now, t.speed_us) {
            f = f.with(Faults::SPEED_STALE);
        }
        if !inputs
            .overrides
            .iter()
            .zip(t.overrides_us)
            .all(|(o, timeout)| fresh(*o, now, timeout))
        {
            f = f.with(Faults::OVERRIDES_STALE);
        }
        let controls_fresh = inputs
            .controls
            .iter()
            .zip(t.controls_us)
            .all(|(c, timeout)| timeout.is_none_or(|us| fresh(*c, now, us)));
        if !controls_fresh {
            f = f.with(Faults::OVERRIDES_STALE);
        }
        let mut command = None;
        if !fresh(inputs.nav, now, t.nav_us) {
            f = f.with(Faults::NAV_STALE);
        } else {
            command = inputs
                .nav
                .and_then(|n| n.value)
                .and_then(Command::from_code)
                .filter(|c| self.policy.has_branch(*c));
            if command.is_none() {
                f = f.with(Faults::NAV_INVALID);
            }
        }
        if now.saturating_sub(tick.frame_at_us) > t.camera_us {
            f = f.with(Faults::CAMERA_STALE);
        }
        if inputs.rejected > self.rejects_seen {
            f = f.with(Faults::RX_REJECTED);
        }
        self.rejects_seen = inputs.rejected;
        if self.overrun_pending {
            f = f.with(Faults::DEADLINE_OVERRUN);
            self.overrun_pending = false;
        }
        (f, command)
    }

    /// One tick at time `now` (µs).
    pub fn step(&mut self, inputs: &VehicleInputs, input: &TickInput<'_>, now: u64) -> TickOutput {
        self.ticks += 1;
        if let Some(prev) = self.last_seq
            && input.frame_seq > prev + 1
        {
            self.frame_gaps += input.frame_seq - prev - 1;
        }
        self.last_seq = Some(input.frame_seq);
        let (health, valid) = self.health(inputs, input, now);
        let command = valid.unwrap_or(Command::FollowLane);
        let speed = inputs.speed.map_or(0.0, |s| s.value);
        let applied = self.guard.applied();
        let state = if self.cfg.policy.state_from_applied {
            VehicleState {
                speed,
                steer: applied.steer(),
                throttle: applied.throttle(),
                brake: applied.brake(),
            }
        } else {
            VehicleState {
                speed,
                ..self.last_raw
            }
        };
        let mut raw = None;
        let mut policy = None;
        let mut ccm_next_speed = None;
        let mut health = health;
        if self.policy.has_branch(command) {
            let pin = PolicyInput {
                frame: input.frame,
                state,
                command,
            };
            if self.policy.step(&pin, &mut self.out).is_ok() {
                self.policy_ticks += 1;
                let o = self.out;
                // NaN inside the model: tract's Tanh and Sigmoid turn it into a
                // finite value, so the controls can look fine; the attention
                // maps' softmax keeps it.
                if !o
                    .attention1
                    .iter()
                    .chain(&o.attention2)
                    .all(|v| v.is_finite())
                {
                    health = health.with(Faults::NON_FINITE_OUTPUT);
                }
                // A CCM that fails is a fault, never a skipped check. (Non-finite
                // controls are the guard's `non_finite_output`, not the CCM's.)
                if [o.steer, o.throttle, o.brake].iter().all(|v| v.is_finite()) {
                    match self.policy.next_speed(o.steer, o.throttle, o.brake, speed) {
                        Ok(v) => ccm_next_speed = Some(v),
                        Err(_) => health = health.with(Faults::CCM_ERROR),
                    }
                }
                raw = Some(RawOutput {
                    stop: o.stop,
                    steer: o.steer,
                    throttle: o.throttle,
                    brake: o.brake,
                    ccm_next_speed,
                });
                let keep = |v: f32| if v.is_finite() { v } else { 0.0 };
                self.last_raw = VehicleState {
                    speed,
                    steer: keep(o.steer).clamp(-1.0, 1.0),
                    throttle: keep(o.throttle).clamp(0.0, 1.0),
                    brake: keep(o.brake).clamp(0.0, 1.0),
                };
                policy = Some(o);
            }
        }
        let gin = GuardInputs {
            raw,
            speed,
            health,
            driver_override: inputs.driver_override(),
            engage_request: input.engage_request,
            disengage_request: input.disengage_request,
            warmed_up: self.policy_ticks >= u64::from(self.cfg.guard.warmup_ticks),
        };
        let guard = self.guard.step(&gin, now);
        TickOutput {
            guard,
            policy,
            ccm_next_speed,
            command,
            state,
            health,
        }
    }

    /// Release control for shutdown (see [`Guard::release`]).
    pub fn release(
        &mut self,
    ) -> (
        crate::control::guard::SafeCommand,
        Option<crate::control::guard::Transition>,
    ) {
        self.guard.release()
    }

    /// Report how long the tick took; an overrun is a fault on the next tick.
    pub fn finish_tick(&mut self, latency_us: u64) {
        if latency_us > self.timeouts.deadline_us {
            self.deadline_misses = self.deadline_misses.saturating_add(1);
            self.overrun_pending = true;
        }
    }
}
