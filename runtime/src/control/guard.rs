//! The coherency guard: turns the policy's raw outputs and the inputs'
//! health into the one command type the CAN TX path accepts.
//!
//! Owns the engagement state machine, the output shaping and the only
//! constructor of [`SafeCommand`]. Pure: time is a value passed in, nothing
//! is allocated, read from a clock or written anywhere, and no input (NaN,
//! infinities, any timing) makes it panic or emit a command outside its
//! limits (the property tests hold it to that).
//!
//! **States**: `Disengaged → Engaged → SoftDisable → Fault`.
//! - Disengaged or Fault → Engaged only on an engage request while every
//!   input is healthy, the policy is warmed up and the driver is not
//!   overriding. It never re-engages by itself.
//! - Engaged → Disengaged on a driver override, on the same tick, and on a
//!   disengage request (the vehicle's cancel button, or its cruise control
//!   switching off, read by the mapping's engage inputs); a disengage
//!   request in Disengaged or Fault cancels an engage request of the same
//!   tick.
//! - Engaged → SoftDisable on any fault (stale speed, navigation or
//!   override message, a rejected frame, a stale camera frame, a non-finite
//!   or missing policy output, an invalid navigation command, a deadline
//!   overrun, a CAN bus error, a camera source error): throttle 0, steer held, brake ramped to the soft-disable brake.
//! - SoftDisable → Fault when the vehicle is still with the brake at its
//!   target, or after `soft_disable_ticks`; → Disengaged on an override or
//!   a disengage request.
//! - Disengaged and Fault send zeros with `engaged = false` (the vehicle
//!   ignores them); every transition carries its reason.
//!
//! **Shaping** while engaged, in order: clamp to [−1, 1] / [0, 1]; the CILRS
//! rule (brake < ε is 0; the larger pedal wins, the other is 0); the CCM
//! check (stage 1 says stop, the CCM predicts the commands would not slow the
//! vehicle: throttle 0, brake at least `incoherent_brake`); the limits table;
//! per-tick rate limits (steer both ways, throttle rise; brake rise at its
//! own, fast rate); finally never both pedals above ε (brake wins).
//!
//! **The CCM check** fires when a stop intention is at least
//! `coherency_threshold` (0.9: a certain stop, where the `stop_threshold`
//! 0.5 says "stop") and the CCM predicts that the commands would not slow
//! the moving vehicle, on `coherency_ticks` (3) engaged ticks in a row.
//! Chosen from the expert's ticks through the runtime on nocrash-small: at
//! the threshold 0.5 and one tick it fired on 10 % of them (a soft
//! intention while the car slows toward a light, or coasts under a CCM
//! without rolling resistance); at 0.7 and 3 ticks on 0.2 % (and on 2 % of
//! an episode that creeps up to a red light's line); at 0.9 on none, while
//! a policy that says stop and throttles is braked from its third tick.
//!
//! **Inertia** (the paper's definition): the vehicle still for
//! `inertia_seconds` while stage 1 says go is counted as an event
//! (telemetry only).

use crate::control::config::{Limits, VehicleConfig};

/// Engagement state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Not in control; zeros with `engaged = false`.
    Disengaged,
    /// In control; shaped policy outputs.
    Engaged,
    /// Leaving control: a controlled brake ramp.
    SoftDisable,
    /// Latched after a soft disable; needs a new engage request.
    Fault,
}

impl Mode {
    /// Value of the `GUARD_STATE` CAN signal.
    pub const fn code(self) -> u8 {
        match self {
            Mode::Disengaged => 0,
            Mode::Engaged => 1,
            Mode::SoftDisable => 2,
            Mode::Fault => 3,
        }
    }

    /// Name for logs.
    pub const fn name(self) -> &'static str {
        match self {
            Mode::Disengaged => "disengaged",
            Mode::Engaged => "engaged",
            Mode::SoftDisable => "soft_disable",
            Mode::Fault => "fault",
        }
    }
}

/// Input-health faults, as a bit field (the `FAULTS` CAN signal).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Faults(pub u16);

impl Faults {
    /// Vehicle speed older than its timeout (or never received).
    pub const SPEED_STALE: Faults = Faults(1 << 0);
    /// Navigation command older than its timeout.
    pub const NAV_STALE: Faults = Faults(1 << 1);
    /// Driver-override message (or a bound engage or disengage input) older than its timeout.
    pub const OVERRIDES_STALE: Faults = Faults(1 << 2);
    /// Camera frame older than its timeout.
    pub const CAMERA_STALE: Faults = Faults(1 << 3);
    /// A received frame was rejected (checksum, counter, DLC) since the last tick.
    pub const RX_REJECTED: Faults = Faults(1 << 4);
    /// The policy gave a NaN or infinite output.
    pub const NON_FINITE_OUTPUT: Faults = Faults(1 << 5);
    /// The policy failed or did not run.
    pub const POLICY_ERROR: Faults = Faults(1 << 6);
    /// The navigation command is not one the bundle has a branch for.
    pub const NAV_INVALID: Faults = Faults(1 << 7);
    /// The previous tick overran its deadline.
    pub const DEADLINE_OVERRUN: Faults = Faults(1 << 8);
    /// The CAN bus reported error frames, bus-off or a socket failure.
    pub const BUS_ERROR: Faults = Faults(1 << 9);
    /// The camera source failed (closed, cut short, wrong size).
    pub const CAMERA_ERROR: Faults = Faults(1 << 10);
    /// The Command Coherency Module failed to run on the policy's controls,
    /// so the coherency check could not be made.
    pub const CCM_ERROR: Faults = Faults(1 << 11);

    /// Every fault with its name, in bit order.
    pub const ALL: [(Faults, &'static str); 12] = [
        (Faults::SPEED_STALE, "speed_stale"),
        (Faults::NAV_STALE, "nav_stale"),
        (Faults::OVERRIDES_STALE, "overrides_stale"),
        (Faults::CAMERA_STALE, "camera_stale"),
        (Faults::RX_REJECTED, "rx_rejected"),
        (Faults::NON_FINITE_OUTPUT, "non_finite_output"),
        (Faults::POLICY_ERROR, "policy_error"),
        (Faults::NAV_INVALID, "nav_invalid"),
        (Faults::DEADLINE_OVERRUN, "deadline_overrun"),
        (Faults::BUS_ERROR, "bus_error"),
        (Faults::CAMERA_ERROR, "camera_error"),
        (Faults::CCM_ERROR, "ccm_error"),
    ];

    /// No fault.
    pub const NONE: Faults = Faults(0);

    /// Whether no bit is set.
    pub const fn is_empty(self) -> bool {
        self.0 == 0
    }

    /// Whether every bit of `other` is set.
    pub const fn contains(self, other: Faults) -> bool {
        self.0 & other.0 == other.0
    }

    /// Union.
    #[must_use]
    pub const fn with(self, other: Faults) -> Faults {
        Faults(self.0 | other.0)
    }

    /// The names of the set bits.
    pub fn names(self) -> impl Iterator<Item = &'static str> {
        Faults::ALL
            .into_iter()
            .filter(move |(f, _)| self.contains(*f))
            .map(|(_, n)| n)
    }
}

/// Why the state changed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    /// An engage request with every condition met.
    EngageRequested,
    /// The driver pressed a pedal or steered.
    DriverOverride,
    /// The vehicle asked to disengage (a cancel button, cruise control off).
    DisengageRequested,
    /// One or more input-health faults.
    Fault(Faults),
    /// The soft-disable ramp finished.
    SoftDisableComplete,
    /// The process is shutting down.
    Shutdown,
}

impl Reason {
    /// A short name for logs and reports (`fault` for any fault: the
    /// [`Display`](core::fmt::Display) form names the faults).
    pub const fn name(self) -> &'static str {
        match self {
            Reason::EngageRequested => "engage_requested",
            Reason::DriverOverride => "driver_override",
            Reason::DisengageRequested => "disengage_requested",
            Reason::Fault(_) => "fault",
            Reason::SoftDisableComplete => "soft_disable_complete",
            Reason::Shutdown => "shutdown",
        }
    }
}

/// The name, or for a fault the fault names joined by `+`
/// (`speed_stale+rx_rejected`).
impl core::fmt::Display for Reason {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Reason::Fault(faults) => {
                for (i, name) in faults.names().enumerate() {
                    if i > 0 {
                        f.write_str("+")?;
                    }
                    f.write_str(name)?;
                }
                Ok(())
            }
            other => f.write_str(other.name()),
        }
    }
}

/// One state change.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Transition {
    /// State before.
    pub from: Mode,
    /// State after.
    pub to: Mode,
    /// Why.
    pub reason: Reason,
}

/// The policy's raw outputs for this tick (any floats).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RawOutput {
    /// Stop intentions: traffic light, pedestrian, vehicle.
    pub stop: [f32; 3],
    /// Steer.
    pub steer: f32,
    /// Throttle.
    pub throttle: f32,
    /// Brake.
    pub brake: f32,
    /// The CCM's predicted next speed for these controls, if it ran.
    pub ccm_next_speed: Option<f32>,
}

impl RawOutput {
    fn is_finite(&self) -> bool {
        self.stop.iter().all(|v| v.is_finite())
            && self.steer.is_finite()
            && self.throttle.is_finite()
            && self.brake.is_finite()
            && self.ccm_next_speed.is_none_or(f32::is_finite)
    }
}

/// What the guard sees each tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuardInputs {
    /// The policy's outputs, or `None` when it failed or did not run.
    pub raw: Option<RawOutput>,
    /// The latest vehicle speed, m/s (may be stale: see `health`).
    pub speed: f32,
    /// Input-health faults computed by the control loop.
    pub health: Faults,
    /// A driver override is active.
    pub driver_override: bool,
    /// Somebody asks to engage.
    pub engage_request: bool,
    /// The vehicle asks to disengage.
    pub disengage_request: bool,
    /// The policy has run its warm-up ticks.
    pub warmed_up: bool,
}

/// The only command the CAN TX path accepts; only the guard builds one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafeCommand {
    steer: f32,
    throttle: f32,
    brake: f32,
    engaged: bool,
    stop: [bool; 3],
}

impl SafeCommand {
    const IDLE: SafeCommand = SafeCommand {
        steer: 0.0,
        throttle: 0.0,
        brake: 0.0,
        engaged: false,
        stop: [false; 3],
    };

    /// Steer, within the limits.
    pub fn steer(&self) -> f32 {
        self.steer
    }
    /// Throttle, within the limits.
    pub fn throttle(&self) -> f32 {
        self.throttle
    }
    /// Brake, within the limits.
    pub fn brake(&self) -> f32 {
        self.brake
    }
    /// Whether the runtime is in control (engaged or soft disable).
    pub fn engaged(&self) -> bool {
        self.engaged
    }
    /// Stop causes: traffic light, pedestrian, vehicle (stage 1 ≥ threshold).
    pub fn stop(&self) -> [bool; 3] {
        self.stop
    }
}

/// What the guard did to the outputs this tick (telemetry).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Interventions(pub u8);

impl Interventions {
    /// A value was clamped to its range or to the limits table.
    pub const CLAMP: Interventions = Interventions(1 << 0);
    /// The CILRS pedal rule changed a pedal.
    pub const PEDAL_RULE: Interventions = Interventions(1 << 1);
    /// The CCM check found the commands incoherent and braked.
    pub const INCOHERENT: Interventions = Interventions(1 << 2);
    /// A rate limit held a value back.
    pub const RATE_LIMIT: Interventions = Interventions(1 << 3);
    /// The soft-disable ramp replaced the policy.
    pub const SOFT_DISABLE: Interventions = Interventions(1 << 4);

    /// Every intervention with its name.
    pub const ALL: [(Interventions, &'static str); 5] = [
        (Interventions::CLAMP, "clamp"),
        (Interventions::PEDAL_RULE, "pedal_rule"),
        (Interventions::INCOHERENT, "incoherent"),
        (Interventions::RATE_LIMIT, "rate_limit"),
        (Interventions::SOFT_DISABLE, "soft_disable"),
    ];

    fn add(&mut self, i: Interventions) {
        self.0 |= i.0;
    }

    /// Whether `i` happened.
    pub const fn contains(self, i: Interventions) -> bool {
        self.0 & i.0 == i.0
    }
}

/// The guard's answer for one tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GuardOutput {
    /// The command to send.
    pub command: SafeCommand,
    /// State after this tick.
    pub mode: Mode,
    /// Faults seen this tick (health and policy).
    pub faults: Faults,
    /// What shaping did.
    pub interventions: Interventions,
    /// The state change this tick, if any.
    pub transition: Option<Transition>,
    /// An engage request refused this tick, with the faults that refused it
    /// (`Faults::NONE` when refused for the override or the warm-up).
    pub engage_refused: Option<Faults>,
    /// An inertia event began this tick.
    pub inertia_event: bool,
}

/// What the guard did over many ticks, counted from their outputs (for
/// summaries: replay's, the closed loop's). Fixed arrays, no allocation.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GuardTally {
    /// Ticks counted.
    pub ticks: u64,
    /// Ticks engaged.
    pub engaged: u64,
    /// Transitions out of `Engaged`.
    pub disengagements: u32,
    /// Inertia events raised.
    pub inertia_events: u32,
    /// Ticks with each intervention, in [`Interventions::ALL`]'s order.
    pub interventions: [u64; Interventions::ALL.len()],
    /// Ticks with each fault, in [`Faults::ALL`]'s order.
    pub faults: [u64; Faults::ALL.len()],
}

impl GuardTally {
    /// Count one tick's output.
    pub fn add(&mut self, g: &GuardOutput) {
        self.ticks += 1;
        self.engaged += u64::from(g.mode == Mode::Engaged);
        if let Some(tr) = g.transition
            && tr.from == Mode::Engaged
        {
            self.disengagements += 1;
        }
        self.inertia_events += u32::from(g.inertia_event);
        for (k, (iv, _)) in Interventions::ALL.iter().enumerate() {
            self.interventions[k] += u64::from(g.interventions.contains(*iv));
        }
        for (k, (f, _)) in Faults::ALL.iter().enumerate() {
            self.faults[k] += u64::from(g.faults.contains(*f));
        }
    }
}

/// The guard's state across ticks.
#[derive(Debug, Clone)]
pub struct Guard {
    cfg: VehicleConfig,
    mode: Mode,
    prev: SafeCommand,
    soft_ticks: u32,
    still_since_us: Option<u64>,
    inertia_flagged: bool,
    incoherent_run: u32,
}

fn finite_or(v: f32, fallback: f32) -> f32 {
    if v.is_finite() { v } else { fallback }
}

impl Guard {
    /// A disengaged guard with these limits.
    pub fn new(cfg: VehicleConfig) -> Guard {
        Guard {
            cfg,
            mode: Mode::Disengaged,
            prev: SafeCommand::IDLE,
            soft_ticks: 0,
            still_since_us: None,
            inertia_flagged: false,
            incoherent_run: 0,
        }
    }

    /// The current state.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The command sent at the previous tick.
    pub fn applied(&self) -> SafeCommand {
        self.prev
    }

    /// Release control for shutdown: disengaged, and the idle command
    /// (zeros, `engaged = false`) to send last.
    pub fn release(&mut self) -> (SafeCommand, Option<Transition>) {
        let from = self.mode;
        self.mode = Mode::Disengaged;
        self.prev = SafeCommand::IDLE;
        let t = (from != Mode::Disengaged).then_some(Transition {
            from,
            to: Mode::Disengaged,
            reason: Reason::Shutdown,
        });
        (SafeCommand::IDLE, t)
    }

    /// One tick: the next state and the command to send.
    pub fn step(&mut self, inp: &GuardInputs, now_us: u64) -> GuardOutput {
        let g = self.cfg.guard;
        let mut faults = inp.health;
        match inp.raw {
            None => faults = faults.with(Faults::POLICY_ERROR),
            Some(r) if !r.is_finite() => faults = faults.with(Faults::NON_FINITE_OUTPUT),
            Some(_) => {}
        }
        let speed = finite_or(inp.speed, 0.0);
        let stop_raw = inp.raw.map_or([0.0; 3], |r| r.stop);
        let stop = stop_raw.map(|v| v.is_finite() && v >= g.stop_threshold);
        let says_stop = stop.iter().any(|&s| s);

        // State machine.
        let from = self.mode;
        let mut transition = None;
        let mut engage_refused = None;
        let mut go = |to: Mode, reason: Reason, mode: &mut Mode| {
            transition = Some(Transition { from, to, reason });
            *mode = to;
        };
        match self.mode {
            Mode::Disengaged | Mode::Fault => {
                if inp.engage_request && !inp.disengage_request {
                    if faults.is_empty() && inp.warmed_up && !inp.driver_override {
                        go(Mode::Engaged, Reason::EngageRequested, &mut self.mode);
                    } else {
                        engage_refused = Some(faults);
                    }
                }
            }
            Mode::Engaged => {
                if inp.driver_override {
                    go(Mode::Disengaged, Reason::DriverOverride, &mut self.mode);
                } else if inp.disengage_request {
                    go(Mode::Disengaged, Reason::DisengageRequested, &mut self.mode);
                } else if !faults.is_empty() {
                    go(Mode::SoftDisable, Reason::Fault(faults), &mut self.mode);
                }
            }
            Mode::SoftDisable => {
                let at_target = self.prev.brake >= g.soft_disable_brake;
                if inp.driver_override {
                    go(Mode::Disengaged, Reason::DriverOverride, &mut self.mode);
                } else if inp.disengage_request {
                    go(Mode::Disengaged, Reason::DisengageRequested, &mut self.mode);
                } else if (at_target && speed < g.still_speed)
                    || self.soft_ticks >= g.soft_disable_ticks
                {
                    go(Mode::Fault, Reason::SoftDisableComplete, &mut self.mode);
                }
            }
        }
        if self.mode != Mode::SoftDisable {
            self.soft_ticks = 0;
        }

        let mut iv = Interventions::default();
        // The CCM check's persistence: strong stop intentions and commands
        // that would not slow the car, tick after tick while engaged.
        let strong_stop = stop_raw
            .iter()
            .any(|&v| v.is_finite() && v >= g.coherency_threshold);
        let not_slowing = inp
            .raw
            .and_then(|r| r.ccm_next_speed)
            .is_some_and(|next| next >= speed - g.ccm_margin);
        self.incoherent_run =
            if self.mode == Mode::Engaged && strong_stop && speed >= g.still_speed && not_slowing {
                self.incoherent_run.saturating_add(1)
            } else {
                0
            };
        let incoherent = self.incoherent_run >= g.coherency_ticks;
        let command = match self.mode {
            Mode::Disengaged | Mode::Fault => SafeCommand::IDLE,
            Mode::SoftDisable => {
                self.soft_ticks = self.soft_ticks.saturating_add(1);
                iv.add(Interventions::SOFT_DISABLE);
                let target = g.soft_disable_brake.min(self.cfg.limits.brake_max);
                let brake = if self.prev.brake < target {
                    (self.prev.brake + g.soft_disable_rate).min(target)
                } else {
                    self.prev.brake.min(self.cfg.limits.brake_max)
                };
                SafeCommand {
                    steer: self.prev.steer,
                    throttle: 0.0,
                    brake,
                    engaged: true,
                    stop,
                }
            }
            Mode::Engaged => {
                // Engaged implies finite raw outputs (faults move us out).
                let raw = inp.raw.unwrap_or_default();
                self.shape(&raw, incoherent, stop, &mut iv)
            }
        };
        self.prev = command;

        // Inertia telemetry.
        let mut inertia_event = false;
        if speed < g.still_speed && !says_stop && inp.raw.is_some() {
            let since = *self.still_since_us.get_or_insert(now_us);
            let still_for = now_us.saturating_sub(since) as f64 / 1e6;
            if still_for >= f64::from(g.inertia_seconds) && !self.inertia_flagged {
                self.inertia_flagged = true;
                inertia_event = true;
            }
        } else {
            self.still_since_us = None;
            self.inertia_flagged = false;
        }

        GuardOutput {
            command,
            mode: self.mode,
            faults,
            interventions: iv,
            transition,
            engage_refused,
            inertia_event,
        }
    }

    fn shape(
        &self,
        raw: &RawOutput,
        incoherent: bool,
        stop: [bool; 3],
        iv: &mut Interventions,
    ) -> SafeCommand {
        let l = self.cfg.limits;
        let g = self.cfg.guard;
        let clamp = |v: f32, lo: f32, hi: f32, iv: &mut Interventions| {
            let c = finite_or(v, 0.0).clamp(lo, hi);
            if c != v {
                iv.add(Interventions::CLAMP);
            }
            c
        };
        let steer = clamp(raw.steer, -1.0, 1.0, iv);
        let throttle = clamp(raw.throttle, 0.0, 1.0, iv);
        let brake = clamp(raw.brake, 0.0, 1.0, iv);
        let (mut throttle, mut brake) = pedal_rule(&l, throttle, brake, iv);
        // CCM coherency: a strong stop, but the commands would not slow the
        // vehicle, for `coherency_ticks` ticks in a row.
        if incoherent {
            throttle = 0.0;
            brake = brake.max(g.incoherent_brake);
            iv.add(Interventions::INCOHERENT);
        }
        let p = self.prev;
        let [steer, throttle, brake] = limit(
            &l,
            [p.steer, p.throttle, p.brake],
            [steer, throttle, brake],
            iv,
        );
        SafeCommand {
            steer,
            throttle,
            brake,
            engaged: true,
            stop,
        }
    }
}

/// The CILRS post-processing of the pedals: a brake below the limits'
/// `pedal_epsilon` is 0, and of two pedals pressed the larger wins.
pub fn pedal_rule(l: &Limits, throttle: f32, brake: f32, iv: &mut Interventions) -> (f32, f32) {
    let (mut throttle, mut brake) = (throttle, brake);
    if brake > 0.0 && brake < l.pedal_epsilon {
        brake = 0.0;
        iv.add(Interventions::PEDAL_RULE);
    }
    if throttle > 0.0 && brake > 0.0 {
        if throttle >= brake {
            brake = 0.0;
        } else {
            throttle = 0.0;
        }
        iv.add(Interventions::PEDAL_RULE);
    }
    (throttle, brake)
}

/// The limits table and the per-tick rate limits from what was applied the
/// tick before (`prev`: steer, throttle, brake), then never both pedals
/// above `pedal_epsilon` (brake wins). Inputs are finite and in range
/// (clamped by the caller); the result is within the limits.
pub fn limit(l: &Limits, prev: [f32; 3], wanted: [f32; 3], iv: &mut Interventions) -> [f32; 3] {
    let clamp = |v: f32, lo: f32, hi: f32, iv: &mut Interventions| {
        let c = finite_or(v, 0.0).clamp(lo, hi);
        if c != v {
            iv.add(Interventions::CLAMP);
        }
        c
    };
    let steer = clamp(wanted[0], -l.steer_max, l.steer_max, iv);
    let throttle = clamp(wanted[1], 0.0, l.throttle_max, iv);
    let brake = clamp(wanted[2], 0.0, l.brake_max, iv);
    let [ps, pt, pb] = prev;
    let limited_steer = ps + (steer - ps).clamp(-l.steer_rate, l.steer_rate);
    let limited_throttle = throttle.min(pt + l.throttle_rate);
    let limited_brake = brake.min(pb + l.brake_rate);
    if limited_steer != steer || limited_throttle != throttle || limited_brake != brake {
        iv.add(Interventions::RATE_LIMIT);
    }
    // Keep within limits after the arithmetic (floating point rounding).
    let steer = limited_steer.clamp(-l.steer_max, l.steer_max);
    let mut throttle = limited_throttle.clamp(0.0, l.throttle_max);
    let brake = limited_brake.clamp(0.0, l.brake_max);
    // Never both pedals above epsilon: brake wins.
    if throttle > l.pedal_epsilon && brake > l.pedal_epsilon {
        throttle = 0.0;
        iv.add(Interventions::PEDAL_RULE);
    }
    [steer, throttle, brake]
}

/// What an engaged guard sends for `wanted` (steer, throttle, brake) after
/// `prev` when stage 1 does not ask to stop: clamped, the pedal rule, the
/// limits table and the rate limits. Data collection drives the expert
/// through it, so that the controls the car received in the data are
/// shaped as the runtime shapes them.
pub fn actuate(l: &Limits, prev: [f32; 3], wanted: [f32; 3]) -> [f32; 3] {
    let mut iv = Interventions::default();
    let steer = finite_or(wanted[0], 0.0).clamp(-1.0, 1.0);
    let throttle = finite_or(wanted[1], 0.0).clamp(0.0, 1.0);
    let brake = finite_or(wanted[2], 0.0).clamp(0.0, 1.0);
    let (throttle, brake) = pedal_rule(l, throttle, brake, &mut iv);
    limit(l, prev, [steer, throttle, brake], &mut iv)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const TICK_US: u64 = 100_000;

    fn healthy(raw: RawOutput) -> GuardInputs {
        GuardInputs {
            raw: Some(raw),
            speed: 5.0,
            health: Faults::NONE,
            driver_override: false,
            engage_request: false,
            disengage_request: false,
            warmed_up: true,
        }
    }

    fn go(throttle: f32) -> RawOutput {
        RawOutput {
            stop: [0.1; 3],
            steer: 0.0,
            throttle,
            brake: 0.0,
            ccm_next_speed: Some(6.0),
        }
    }

    fn engaged_guard() -> Guard {
        let mut g = Guard::new(VehicleConfig::default());
        let out = g.step(
            &GuardInputs {
                engage_request: true,
                ..healthy(go(0.5))
            },
            0,
        );
        assert_eq!(out.mode, Mode::Engaged);
        g
    }

    #[test]
    fn a_disengage_request_hands_control_back_and_cancels_an_engage() {
        // Engaged → Disengaged, on the same tick, with its reason.
        let mut g = engaged_guard();
        let out = g.step(
            &GuardInputs {
                disengage_request: true,
                ..healthy(go(0.5))
            },
            50_000,
        );
        assert_eq!(out.mode, Mode::Disengaged);
        assert!(!out.command.engaged() && out.command.throttle() == 0.0);
        assert_eq!(
            out.transition.map(|t| t.reason),
            Some(Reason::DisengageRequested)
        );
        // In the same tick as an engage request, the disengage wins.
        let out = g.step(
            &GuardInputs {
                engage_request: true,
                disengage_request: true,
                ..healthy(go(0.5))
            },
            100_000,
        );
        assert_eq!((out.mode, out.transition), (Mode::Disengaged, None));
        // From the soft-disable ramp too.
        let mut g = engaged_guard();
        let out = g.step(
            &GuardInputs {
                health: Faults::SPEED_STALE,
                ..healthy(go(0.5))
            },
            50_000,
        );
        assert_eq!(out.mode, Mode::SoftDisable);
        let out = g.step(
            &GuardInputs {
                health: Faults::SPEED_STALE,
                disengage_request: true,
                ..healthy(go(0.5))
            },
            100_000,
        );
        assert_eq!(out.mode, Mode::Disengaged);
        assert_eq!(Reason::DisengageRequested.name(), "disengage_requested");
    }

    #[test]
    fn engages_only_on_request_with_everything_healthy() {
        let mut g = Guard::new(VehicleConfig::default());
        let out = g.step(&healthy(go(0.5)), 0);
        assert_eq!(out.mode, Mode::Disengaged);
        assert!(!out.command.engaged() && out.command.throttle() == 0.0);
        for (what, inp) in [
            (
                "stale speed",
                GuardInputs {
                    health: Faults::SPEED_STALE,
                    engage_request: true,
                    ..healthy(go(0.5))
                },
            ),
            (
                "override",
                GuardInputs {
                    driver_override: true,
                    engage_request: true,
                    ..healthy(go(0.5))
                },
            ),
            (
                "cold policy",
                GuardInputs {
                    warmed_up: false,
                    engage_request: true,
                    ..healthy(go(0.5))
                },
            ),
            (
                "no policy output",
                GuardInputs {
                    raw: None,
                    engage_request: true,
                    ..healthy(go(0.5))
                },
            ),
        ] {
            let out = g.step(&inp, 0);
            assert_eq!(out.mode, Mode::Disengaged, "{what}");
            assert!(out.engage_refused.is_some(), "{what}");
        }
        let out = g.step(
            &GuardInputs {
                engage_request: true,
                ..healthy(go(0.5))
            },
            0,
        );
        assert_eq!(out.mode, Mode::Engaged);
        assert_eq!(
            out.transition.map(|t| t.reason),
            Some(Reason::EngageRequested)
        );
    }

    #[test]
    fn stale_speed_soft_disables_on_that_tick_then_faults_and_never_reengages_alone() {
        let mut g = engaged_guard();
        for i in 1..5 {
            assert_eq!(g.step(&healthy(go(0.5)), i * TICK_US).mode, Mode::Engaged);
        }
        let out = g.step(
            &GuardInputs {
                health: Faults::SPEED_STALE,
                ..healthy(go(0.5))
            },
            5 * TICK_US,
        );
        assert_eq!(out.mode, Mode::SoftDisable);
        assert_eq!(
            out.transition.unwrap().reason,
            Reason::Fault(Faults::SPEED_STALE)
        );
        assert_eq!(out.command.throttle(), 0.0);
        assert!(out.command.brake() > 0.0);
        // The ramp rises to its target, then (vehicle still) latches fault.
        let mut last = out.command.brake();
        let mut mode = out.mode;
        for i in 6..40 {
            let o = g.step(
                &GuardInputs {
                    speed: 0.0,
                    ..healthy(go(0.9))
                },
                i * TICK_US,
            );
            assert_eq!(o.command.throttle(), 0.0, "no throttle while not engaged");
            if o.mode == Mode::SoftDisable {
                assert!(o.command.brake() >= last);
                last = o.command.brake();
            }
            mode = o.mode;
        }
        assert_eq!(mode, Mode::Fault);
        // Healthy inputs alone never re-engage.
        for i in 40..60 {
            let o = g.step(&healthy(go(0.9)), i * TICK_US);
            assert_eq!(o.mode, Mode::Fault);
            assert!(!o.command.engaged() && o.command.throttle() == 0.0);
        }
        // A new engage request does, and throttle ramps up from zero.
        let o = g.step(
            &GuardInputs {
                engage_request: true,
                ..healthy(go(0.9))
            },
            60 * TICK_US,
        );
        assert_eq!(o.mode, Mode::Engaged);
        assert!(o.command.throttle() <= VehicleConfig::default().limits.throttle_rate + 1e-6);
    }

    #[test]
    fn driver_override_disengages_on_the_same_tick() {
        let mut g = engaged_guard();
        let o = g.step(
            &GuardInputs {
                driver_override: true,
                ..healthy(go(0.5))
            },
            TICK_US,
        );
        assert_eq!(o.mode, Mode::Disengaged);
        assert_eq!(o.transition.unwrap().reason, Reason::DriverOverride);
        assert!(!o.command.engaged() && o.command.throttle() == 0.0 && o.command.brake() == 0.0);
    }

    #[test]
    fn non_finite_output_soft_disables() {
        let mut g = engaged_guard();
        let mut raw = go(0.5);
        raw.steer = f32::NAN;
        let o = g.step(&healthy(raw), TICK_US);
        assert_eq!(o.mode, Mode::SoftDisable);
        assert!(o.faults.contains(Faults::NON_FINITE_OUTPUT));
        assert!(o.command.steer().is_finite());
    }

    #[test]
    fn actuate_is_the_engaged_guards_shaping_without_a_stop() {
        let cfg = VehicleConfig::default();
        let mut g = Guard::new(cfg);
        let _ = g.step(
            &GuardInputs {
                engage_request: true,
                ..healthy(RawOutput::default())
            },
            0,
        );
        let mut prev = [0.0f32; 3];
        for (k, want) in [
            [0.5, 0.9, 0.0],
            [0.4, 0.9, 0.02],
            [-1.2, 0.2, 0.6],
            [0.0, 0.0, 1.0],
            [0.3, 0.7, 0.0],
        ]
        .into_iter()
        .enumerate()
        {
            let raw = RawOutput {
                steer: want[0],
                throttle: want[1],
                brake: want[2],
                ..RawOutput::default()
            };
            let c = g.step(&healthy(raw), (k as u64 + 1) * TICK_US).command;
            prev = actuate(&cfg.limits, prev, want);
            assert_eq!([c.steer(), c.throttle(), c.brake()], prev, "step {k}");
        }
    }

    #[test]
    fn cilrs_rule_rate_limits_and_ccm_check() {
        let mut g = engaged_guard();
        // Brake below epsilon is zero; the larger pedal wins.
        let o = g.step(
            &healthy(RawOutput {
                throttle: 0.3,
                brake: 0.04,
                ..go(0.3)
            }),
            TICK_US,
        );
        assert_eq!(o.command.brake(), 0.0);
        let o = g.step(
            &healthy(RawOutput {
                throttle: 0.2,
                brake: 0.6,
                ..go(0.2)
            }),
            2 * TICK_US,
        );
        assert_eq!(o.command.throttle(), 0.0);
        assert!(
            o.command.brake() > 0.5,
            "brake may rise fast: {}",
            o.command.brake()
        );
        // Steer is rate limited.
        let o = g.step(
            &healthy(RawOutput {
                steer: 1.0,
                ..go(0.0)
            }),
            3 * TICK_US,
        );
        assert!((o.command.steer() - 0.15).abs() < 1e-6);
        assert!(o.interventions.contains(Interventions::RATE_LIMIT));
        // Stage 1 says stop but the CCM predicts no slowing: incoherent, brake.
        let stop_but_go = RawOutput {
            stop: [0.9, 0.0, 0.0],
            steer: 0.15,
            throttle: 0.6,
            brake: 0.0,
            ccm_next_speed: Some(5.5),
        };
        // Two ticks of it are let pass; the third brakes.
        let ticks = VehicleConfig::default().guard.coherency_ticks;
        assert_eq!(ticks, 3);
        for k in 0..ticks - 1 {
            let o = g.step(&healthy(stop_but_go), (4 + u64::from(k)) * TICK_US);
            assert!(
                !o.interventions.contains(Interventions::INCOHERENT),
                "tick {k}"
            );
        }
        let o = g.step(&healthy(stop_but_go), 10 * TICK_US);
        assert!(o.interventions.contains(Interventions::INCOHERENT));
        assert_eq!(o.command.throttle(), 0.0);
        assert!(o.command.brake() >= 0.3);
        assert_eq!(o.command.stop(), [true, false, false]);
        // It goes on braking while the policy keeps it up.
        let o = g.step(&healthy(stop_but_go), 11 * TICK_US);
        assert!(o.interventions.contains(Interventions::INCOHERENT));
        // The same stop with commands that do slow the vehicle is coherent.
        let coherent = RawOutput {
            ccm_next_speed: Some(4.0),
            throttle: 0.0,
            brake: 0.4,
            ..stop_but_go
        };
        let o = g.step(&healthy(coherent), 12 * TICK_US);
        assert!(!o.interventions.contains(Interventions::INCOHERENT));
        // A soft intention (below the coherency threshold) while the car
        // is driven on is a car slowing toward a light: never incoherent.
        let soft = RawOutput {
            stop: [0.6, 0.0, 0.0],
            ..stop_but_go
        };
        for k in 0..20 {
            let o = g.step(&healthy(soft), (13 + k) * TICK_US);
            assert!(
                !o.interventions.contains(Interventions::INCOHERENT),
                "tick {k}"
            );
        }
    }

    #[test]
    fn inertia_is_counted_once_per_episode_of_stillness() {
        let mut g = engaged_guard();
        let still = GuardInputs {
            speed: 0.0,
            ..healthy(go(0.0))
        };
        let events: usize = (1..=200)
            .map(|i| g.step(&still, i * TICK_US).inertia_event as usize)
            .sum();
        assert_eq!(events, 1);
        // Moving resets it; a second long stop counts again.
        g.step(&healthy(go(0.2)), 201 * TICK_US);
        let events: usize = (202..=300)
            .map(|i| g.step(&still, i * TICK_US).inertia_event as usize)
            .sum();
        assert_eq!(events, 1);
    }

    fn any_f32() -> impl Strategy<Value = f32> {
        prop_oneof![
            4 => -2.0f32..2.0,
            1 => Just(f32::NAN),
            1 => Just(f32::INFINITY),
            1 => Just(f32::NEG_INFINITY),
            1 => any::<f32>(),
        ]
    }

    fn any_inputs() -> impl Strategy<Value = (GuardInputs, u64)> {
        (
            proptest::option::weighted(
                0.9,
                (
                    proptest::array::uniform3(any_f32()),
                    any_f32(),
                    any_f32(),
                    any_f32(),
                    proptest::option::of(any_f32()),
                ),
            ),
            any_f32(),
            any::<u16>(),
            proptest::bool::weighted(0.05),
            proptest::bool::weighted(0.2),
            proptest::bool::weighted(0.9),
            (0u64..1_000_000, proptest::bool::weighted(0.05)),
        )
            .prop_map(|(raw, speed, health, ov, engage, warm, (dt, cancel))| {
                let raw = raw.map(|(stop, steer, throttle, brake, ccm)| RawOutput {
                    stop,
                    steer,
                    throttle,
                    brake,
                    ccm_next_speed: ccm,
                });
                // Mostly healthy, sometimes any fault bits.
                let health = if health % 4 == 0 {
                    Faults(health)
                } else {
                    Faults::NONE
                };
                (
                    GuardInputs {
                        raw,
                        speed: speed.abs() * 5.0,
                        health,
                        driver_override: ov,
                        engage_request: engage,
                        disengage_request: cancel,
                        warmed_up: warm,
                    },
                    dt,
                )
            })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(256))]
        #[test]
        fn no_input_sequence_breaks_the_limits(seq in proptest::collection::vec(any_inputs(), 1..200)) {
            let cfg = VehicleConfig::default();
            let l = cfg.limits;
            let mut g = Guard::new(cfg);
            let mut now = 0u64;
            let mut prev = g.applied();
            for (inp, dt) in seq {
                now = now.saturating_add(dt);
                let o = g.step(&inp, now);
                let c = o.command;
                prop_assert!(c.steer().is_finite() && c.throttle().is_finite() && c.brake().is_finite());
                prop_assert!(c.steer().abs() <= l.steer_max);
                prop_assert!((0.0..=l.throttle_max).contains(&c.throttle()));
                prop_assert!((0.0..=l.brake_max).contains(&c.brake()));
                prop_assert!(!(c.throttle() > l.pedal_epsilon && c.brake() > l.pedal_epsilon));
                if o.mode != Mode::Engaged {
                    prop_assert_eq!(c.throttle(), 0.0);
                }
                if o.mode == Mode::Engaged && prev.engaged() {
                    prop_assert!((c.steer() - prev.steer()).abs() <= l.steer_rate + 1e-5);
                    prop_assert!(c.throttle() <= prev.throttle() + l.throttle_rate + 1e-5);
                }
                // Never engaged from a non-engaged state without a request.
                if let Some(t) = o.transition
                    && t.to == Mode::Engaged
                {
                    prop_assert!(inp.engage_request && !inp.driver_override);
                }
                prev = c;
            }
        }
    }
}
