//! The control core: one camera frame, the latest CAN inputs and the time in;
//! the guarded command out. `Controller::step(&rx, &input, now)`.
//!
//! Owns the tick: input health from timestamps (speed, navigation command
//! and override freshness from the DBC cycle times, rejected frames since
//! the last tick, the camera frame's age, the previous tick's deadline), the
//! state token, the policy call (only the commanded branch) and the CCM, and
//! the guard. Time is passed in (µs on the loop's clock); the core reads no
//! clock, does no I/O, allocates nothing per tick and never panics: every
//! failure becomes a guard fault with a reason.
//!
//! **State token** (our reading of the paper's "speed, steer, throttle,
//! brake at t − 1"): the vehicle speed now, from CAN, and the controls
//! *applied* at the previous tick (the guard's output), so the policy sees
//! what the vehicle actually did. `guard.state_from_applied = false` feeds
//! the policy's own previous raw predictions instead.

use crate::can_io::RxStore;
use crate::config::VehicleConfig;
use crate::contract::Command;
use crate::guard::{Faults, Guard, GuardInputs, GuardOutput, RawOutput};
use crate::policy::{Policy, PolicyInput, PolicyOutput, VehicleState};
use crate::preprocess::Frame;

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

/// Timeouts resolved to µs at start.
#[derive(Debug, Clone, Copy)]
struct Timeouts {
    speed: u64,
    nav: u64,
    overrides: u64,
    camera: u64,
    deadline: u64,
}

/// The control loop's state across ticks, with its policy.
pub struct Controller<P: Policy> {
    policy: P,
    guard: Guard,
    cfg: VehicleConfig,
    timeouts: Timeouts,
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

fn fresh<T>(s: Option<crate::can_io::Stamped<T>>, now: u64, timeout: u64) -> bool {
    s.is_some_and(|s| now.saturating_sub(s.at_us) <= timeout)
}

impl<P: Policy> Controller<P> {
    /// A controller for this policy, config and RX store (timeouts from its DBC).
    pub fn new(policy: P, cfg: VehicleConfig, rx: &RxStore) -> Controller<P> {
        let t = cfg.timeouts;
        let map = rx.mapping();
        let timeouts = Timeouts {
            speed: rx.timeout_us(map.speed.message, t.speed_ms, t.stale_periods),
            nav: rx.timeout_us(map.nav_command.message, t.nav_ms, t.stale_periods),
            overrides: rx.timeout_us(map.brake_pedal.message, t.overrides_ms, t.stale_periods),
            camera: u64::from(t.camera_ms) * 1000,
            deadline: u64::from(t.deadline_ms) * 1000,
        };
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

    /// The speed timeout in µs (from the DBC or the config).
    pub fn speed_timeout_us(&self) -> u64 {
        self.timeouts.speed
    }

    /// Input health at `now`.
    fn health(
        &mut self,
        rx: &RxStore,
        input: &TickInput<'_>,
        now: u64,
    ) -> (Faults, Option<Command>) {
        let mut f = input.io_faults;
        let t = self.timeouts;
        if !fresh(rx.speed, now, t.speed) {
            f = f.with(Faults::SPEED_STALE);
        }
        if !fresh(rx.overrides, now, t.overrides) {
            f = f.with(Faults::OVERRIDES_STALE);
        }
        let mut command = None;
        if !fresh(rx.nav, now, t.nav) {
            f = f.with(Faults::NAV_STALE);
        } else {
            command = rx
                .nav
                .and_then(|n| n.value)
                .and_then(Command::from_code)
                .filter(|c| self.policy.has_branch(*c));
            if command.is_none() {
                f = f.with(Faults::NAV_INVALID);
            }
        }
        if now.saturating_sub(input.frame_at_us) > t.camera {
            f = f.with(Faults::CAMERA_STALE);
        }
        let rejected = rx.rejects.total();
        if rejected > self.rejects_seen {
            f = f.with(Faults::RX_REJECTED);
        }
        self.rejects_seen = rejected;
        if self.overrun_pending {
            f = f.with(Faults::DEADLINE_OVERRUN);
            self.overrun_pending = false;
        }
        (f, command)
    }

    /// One tick at time `now` (µs).
    pub fn step(&mut self, rx: &RxStore, input: &TickInput<'_>, now: u64) -> TickOutput {
        self.ticks += 1;
        if let Some(prev) = self.last_seq
            && input.frame_seq > prev + 1
        {
            self.frame_gaps += input.frame_seq - prev - 1;
        }
        self.last_seq = Some(input.frame_seq);
        let (health, valid) = self.health(rx, input, now);
        let command = valid.unwrap_or(Command::FollowLane);
        let speed = rx.speed.map_or(0.0, |s| s.value);
        let applied = self.guard.applied();
        let state = if self.cfg.guard.state_from_applied {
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
        if self.policy.has_branch(command) {
            let pin = PolicyInput {
                frame: input.frame,
                state,
                command,
            };
            if self.policy.step(&pin, &mut self.out).is_ok() {
                self.policy_ticks += 1;
                let o = self.out;
                ccm_next_speed = self
                    .policy
                    .next_speed(o.steer, o.throttle, o.brake, speed)
                    .ok();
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
            driver_override: rx.overrides.is_some_and(|o| o.value.any()),
            engage_request: input.engage_request,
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
    pub fn release(&mut self) -> (crate::guard::SafeCommand, Option<crate::guard::Transition>) {
        self.guard.release()
    }

    /// Report how long the tick took; an overrun is a fault on the next tick.
    pub fn finish_tick(&mut self, latency_us: u64) {
        if latency_us > self.timeouts.deadline {
            self.deadline_misses = self.deadline_misses.saturating_add(1);
            self.overrun_pending = true;
        }
    }
}
