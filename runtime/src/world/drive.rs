//! The closed loop in lockstep: the world on the runtime's real interfaces,
//! the world's clock driving the runtime's loop.
//!
//! Owns [`drive`], which runs one episode of a [`Scenario`] through a
//! [`Runtime`] (the vehicle's RX checks, control core, guard, TX schedule
//! and encoding), the [`Score`] it ends with (NoCrash's outcome and the
//! infractions), and the oracle policies whose outcome is known ([`Oracle`]:
//! the expert, a car that never moves, one that steers into the kerb, one
//! that runs red lights). What crosses between the world and the runtime
//! crosses as on the vehicle:
//!
//! - the central camera (800 × 600, CARLA100's mount) is rendered at
//!   [`CAMERA_HZ`] and handed to the runtime's camera path as RGB24, with
//!   its capture time;
//! - the ego car's speed, the driver overrides (none) and the route
//!   planner's high-level command go out as CAN frames through the
//!   vehicle-side sender ([`VehicleSender`]: each message at its DBC cycle
//!   time, counters, checksums, the vehicle mapping);
//! - the runtime's `DRIVE_COMMAND` frames are read by the vehicle-side
//!   receiver ([`VehicleReceiver`]: checksum, counter) and applied to the
//!   ego car from the first world step *after* their arrival: the world
//!   steps every [`STEP_US`] (50 ms, the drive command's cycle), so a
//!   camera frame at `t` acts from `t + 50 ms` at the earliest, and a
//!   command that waits for its TX slot waits as it would on the bus.
//!   A command with `engaged` clear applies no throttle (its brake and
//!   steer are the runtime's zeros, or the soft-disable ramp).
//!
//! The runtime's tick latency on the manual clock is 0: the loop runs as
//! fast as the renderer and the policy allow, and the same scenario, policy
//! and interface give the same frames, byte for byte, and the same score.
//! The driver engages whenever the guard is disengaged or latched
//! (disengagements are counted, not ended on): the score says how often
//! the guard took control back.
//!
//! **The score** ([`Score`]), NoCrash's rules: the episode ends at the goal
//! (success), at the first collision (by kind: vehicle, pedestrian, other),
//! or at the time-out (the route's length at 5 km/h plus 20 s). Kept on the
//! way: red lights crossed; lane invasions (the car's share over the other
//! lane rising above 0.4) and sidewalk invasions (its share off the road
//! rising above 0.3), CARLA 0.8's benchmark thresholds, each an event when
//! it starts; route completion; the guard's interventions and faults (in
//! ticks); and **inertia**: the car still (below 0.1 m/s) for 8 s while
//! nothing requires it to stop — no light, pedestrian, vehicle or junction
//! in the expert's attention ([`Expert::decide`]'s speed factors all 1).
//!
//! Allocates per episode (the runtime, the renderer's buffers), not per
//! step beyond what the sink does with what it is handed; does no I/O
//! itself (the [`Sink`] does); never panics on any policy output.

use core::ops::ControlFlow;
use std::cell::Cell;
use std::rc::Rc;

use statedrive_can::database::Database;
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::VehicleMapping;
use statedrive_can::vehicle::{
    DriveCommand, FromRuntime, Tamper, VehicleReceiver, VehicleSender, VehicleSignals, next_on_grid,
};

use crate::Runtime;
use crate::control::TickOutput;
use crate::control::config::VehicleConfig;
use crate::control::guard::{Faults, Interventions, Mode};
use crate::driver::{Driver, Engage, Input, Vehicle, lockstep};
use crate::model::contract::Command;
use crate::model::policy::{Policy, PolicyError, PolicyInput, PolicyOutput};
use crate::world::camera::Camera;
use crate::world::episode::{Episode, Route};
use crate::world::expert::{Decision, Expert};
use crate::world::render::{Frame, Renderer, Solid};
use crate::world::town::Town;
use crate::world::traffic::Density;
use crate::world::vehicle::Control;
use crate::world::weather::Weather;

/// The camera's rate, Hz: CARLA100's, the rate the agent is trained at.
pub const CAMERA_HZ: f64 = 10.0;
/// The world's step, µs: the drive command's cycle in the default DBC.
pub const STEP_US: u64 = 50_000;
/// Below this the car is still, m/s.
pub const STILL_SPEED: f64 = 0.1;
/// Still this long while nothing requires a stop is inertia, s.
pub const INERTIA_S: f64 = 8.0;
/// A lane invasion starts when the share over the other lane rises above this.
pub const OTHERLANE_THRESHOLD: f64 = 0.4;
/// A sidewalk invasion starts when the share off the road rises above this.
pub const OFFROAD_THRESHOLD: f64 = 0.3;

/// NoCrash's time-out for a route of `length` m: at 5 km/h, plus 20 s.
pub fn timeout_s(length: f64) -> f64 {
    length / (5.0 / 3.6) + 20.0
}

/// One episode to drive.
#[derive(Debug, Clone)]
pub struct Scenario {
    /// The route.
    pub route: Route,
    /// The weather.
    pub weather: Weather,
    /// The traffic.
    pub density: Density,
    /// The seed of the traffic (and the lights' phases).
    pub seed: u64,
    /// End the episode (as a time-out) by this time if NoCrash's time-out
    /// comes later, s: quick checks, not scores.
    pub time_limit_s: Option<f64>,
}

/// The vehicle interface the runtime drives through.
#[derive(Debug, Clone)]
pub struct Interface {
    /// The runtime's vehicle config.
    pub cfg: VehicleConfig,
    /// The DBC.
    pub db: Database,
    /// The mapping resolved against it.
    pub map: VehicleMapping,
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    /// At the goal.
    Success,
    /// On a collision.
    Collision,
    /// At the time-out.
    Timeout,
}

impl Outcome {
    /// Its name in tables and files.
    pub const fn name(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Collision => "collision",
            Outcome::Timeout => "timeout",
        }
    }
}

/// What an episode was: NoCrash's outcome and everything counted on the way.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Score {
    /// How it ended.
    pub outcome: Outcome,
    /// The collision's kind (`vehicle`, `pedestrian`, `other`), if one ended it.
    pub collision: Option<String>,
    /// The car was still for [`INERTIA_S`] while nothing required a stop.
    pub inertia: bool,
    /// When that first happened, s.
    pub inertia_at_s: Option<f64>,
    /// Simulated time, s.
    pub time_s: f64,
    /// The time-out (NoCrash's, or the scenario's time limit if sooner), s.
    pub timeout_s: f64,
    /// The route's length, m.
    pub route_m: f64,
    /// The share of the route driven, 0–1.
    pub completion: f64,
    /// Distance driven, m.
    pub distance_m: f64,
    /// Red lights crossed.
    pub red_lights: u32,
    /// Stop lines with a light the car crossed (any state): the lights met.
    #[serde(default)]
    pub lights_crossed: u32,
    /// Lane invasions (events).
    pub lane_invasions: u32,
    /// Sidewalk invasions (events).
    pub sidewalk_invasions: u32,
    /// The greatest share over the other lane, 0–1.
    pub otherlane_max: f64,
    /// The greatest share off the road, 0–1.
    pub offroad_max: f64,
    /// Collision impulse against vehicles, pedestrians, other, kg·m/s.
    pub impulse: [f64; 3],
    /// Ticks the runtime ran.
    pub ticks: u64,
    /// Ticks it was engaged.
    pub engaged_ticks: u64,
    /// Times the guard left `engaged`.
    pub disengagements: u32,
    /// Inertia events the guard raised.
    pub guard_inertia_events: u32,
    /// Ticks with each intervention, in [`Interventions::ALL`]'s order.
    pub interventions: Vec<(String, u64)>,
    /// Ticks with each fault, in [`Faults::ALL`]'s order (only those seen).
    pub faults: Vec<(String, u64)>,
    /// CAN frames the vehicle sent.
    pub vehicle_frames: u64,
    /// Drive commands the vehicle read.
    pub drive_frames: u64,
    /// The runtime's frames the vehicle found bad (checksum, counter).
    pub bad_runtime_frames: u64,
    /// The vehicle's frames the runtime rejected.
    pub rx_rejects: u64,
    /// The policy against the shadow expert on the way (the online error).
    #[serde(default)]
    pub shadow: ShadowScore,
}

/// The policy against the shadow expert over an episode: on every tick the
/// policy ran while the guard was engaged, its raw outputs beside the
/// expert's labels for the same state (what data collection would have
/// written there). This is the online error per control, and where the
/// policy first left the expert.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShadowScore {
    /// Ticks compared.
    pub ticks: u64,
    /// Mean absolute difference of steer, throttle and brake.
    pub mae: [f64; 3],
    /// Mean absolute difference of the three stop intentions (light,
    /// pedestrian, vehicle) against the expert's targets.
    pub stop_mae: [f64; 3],
    /// The first time the policy's pedals (throttle − brake) were more than
    /// [`DIVERGE_PEDALS`] from the expert's on [`DIVERGE_TICKS`] ticks in a
    /// row, s (when the first of them was taken); none if never.
    pub diverged_at_s: Option<f64>,
}

/// The most any counter of one [`Score`] may read back (events, frames,
/// ticks): an hour at 20 Hz is 72 000 ticks, so this is far above any
/// episode and far below where sums over many episodes could overflow.
pub const MAX_COUNT: u64 = 100_000_000;
/// The longest episode a score may claim, s.
pub const MAX_TIME_S: f64 = 100_000.0;
/// The longest distance or route a score may claim, m.
pub const MAX_DISTANCE_M: f64 = 1_000_000.0;

impl Score {
    /// Refuse a score read back from a file that no episode could have made:
    /// a value that is not finite or out of its range, a collision kind
    /// that is not one of the three, an outcome and a collision that
    /// disagree, a counter above [`MAX_COUNT`]. What is wrong is named.
    pub fn check(&self) -> Result<(), String> {
        let within = |name: &str, v: f64, lo: f64, hi: f64| -> Result<(), String> {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(format!("`{name}` is {v}, outside [{lo}, {hi}]"))
            }
        };
        within("completion", self.completion, 0.0, 1.0)?;
        within("otherlane_max", self.otherlane_max, 0.0, 1.0)?;
        within("offroad_max", self.offroad_max, 0.0, 1.0)?;
        within("time_s", self.time_s, 0.0, MAX_TIME_S)?;
        within("timeout_s", self.timeout_s, 0.0, MAX_TIME_S)?;
        within("route_m", self.route_m, 0.0, MAX_DISTANCE_M)?;
        within("distance_m", self.distance_m, 0.0, MAX_DISTANCE_M)?;
        if let Some(t) = self.inertia_at_s {
            within("inertia_at_s", t, 0.0, MAX_TIME_S)?;
        }
        for (i, v) in self.impulse.iter().enumerate() {
            within(&format!("impulse[{i}]"), *v, 0.0, 1e12)?;
        }
        for (i, v) in self
            .shadow
            .mae
            .iter()
            .chain(&self.shadow.stop_mae)
            .enumerate()
        {
            within(&format!("shadow mae[{i}]"), *v, 0.0, 2.0)?;
        }
        if let Some(t) = self.shadow.diverged_at_s {
            within("shadow.diverged_at_s", t, 0.0, MAX_TIME_S)?;
        }
        match (self.outcome, self.collision.as_deref()) {
            (Outcome::Collision, Some("vehicle" | "pedestrian" | "other")) | (_, None) => {}
            (Outcome::Collision, Some(k)) => {
                return Err(format!(
                    "collision kind `{}` is not vehicle, pedestrian or other",
                    k.escape_debug()
                ));
            }
            (o, Some(_)) => return Err(format!("outcome {} with a collision", o.name())),
        }
        if self.outcome == Outcome::Collision && self.collision.is_none() {
            return Err("outcome collision without its kind".into());
        }
        let counts = [
            ("red_lights", u64::from(self.red_lights)),
            ("lights_crossed", u64::from(self.lights_crossed)),
            ("lane_invasions", u64::from(self.lane_invasions)),
            ("sidewalk_invasions", u64::from(self.sidewalk_invasions)),
            ("disengagements", u64::from(self.disengagements)),
            ("guard_inertia_events", u64::from(self.guard_inertia_events)),
            ("ticks", self.ticks),
            ("engaged_ticks", self.engaged_ticks),
            ("vehicle_frames", self.vehicle_frames),
            ("drive_frames", self.drive_frames),
            ("bad_runtime_frames", self.bad_runtime_frames),
            ("rx_rejects", self.rx_rejects),
            ("shadow.ticks", self.shadow.ticks),
        ];
        let listed = self
            .interventions
            .iter()
            .chain(&self.faults)
            .map(|(n, k)| (n.as_str(), *k));
        for (name, k) in counts.into_iter().chain(listed) {
            if k > MAX_COUNT {
                return Err(format!(
                    "`{}` is {k}, more than {MAX_COUNT}",
                    name.escape_debug()
                ));
            }
        }
        if self.engaged_ticks > self.ticks {
            return Err(format!(
                "{} engaged ticks of {} ticks",
                self.engaged_ticks, self.ticks
            ));
        }
        Ok(())
    }
}

/// Pedals (throttle − brake) further than this from the expert's disagree.
pub const DIVERGE_PEDALS: f32 = 0.5;
/// Ticks in a row of disagreeing pedals that make a divergence (1 s at 10 Hz).
pub const DIVERGE_TICKS: u32 = 10;

/// Adds up a [`ShadowScore`] tick by tick.
#[derive(Debug, Clone, Copy, Default)]
struct ShadowTally {
    ticks: u64,
    sums: [f64; 6],
    run: u32,
    run_start: f64,
    diverged_at_s: Option<f64>,
}

impl ShadowTally {
    fn add(
        &mut self,
        time: f64,
        policy: [f32; 3],
        stop: [f32; 3],
        expert: [f32; 3],
        expert_stop: [f32; 3],
    ) {
        self.ticks += 1;
        for i in 0..3 {
            self.sums[i] += f64::from((policy[i] - expert[i]).abs());
            self.sums[3 + i] += f64::from((stop[i] - expert_stop[i]).abs());
        }
        let pedals = |c: [f32; 3]| c[1] - c[2];
        if (pedals(policy) - pedals(expert)).abs() > DIVERGE_PEDALS {
            if self.run == 0 {
                self.run_start = time;
            }
            self.run += 1;
            if self.run >= DIVERGE_TICKS && self.diverged_at_s.is_none() {
                self.diverged_at_s = Some(self.run_start);
            }
        } else {
            self.run = 0;
        }
    }

    fn score(&self) -> ShadowScore {
        let n = self.ticks.max(1) as f64;
        let m = |i: usize| self.sums[i] / n;
        ShadowScore {
            ticks: self.ticks,
            mae: [m(0), m(1), m(2)],
            stop_mae: [m(3), m(4), m(5)],
            diverged_at_s: self.diverged_at_s,
        }
    }
}

/// One tick as the trace keeps it.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TraceRow {
    /// Simulated time, s.
    pub time: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// Position, m.
    pub at: [f64; 2],
    /// The navigation command (CARLA code).
    pub nav: u8,
    /// The state token the policy was fed: speed (m/s), steer, throttle,
    /// brake (the previous tick's, as the runtime's config chooses them).
    pub state: [f32; 4],
    /// The shadow expert: the expert's label (steer, throttle, brake) for
    /// the state the car was in when this tick's camera frame was taken,
    /// as data collection would have written it there.
    pub expert: [f32; 3],
    /// The shadow expert's stop intentions (`1 −` its speed factors: light,
    /// pedestrian, vehicle), the targets stage 1 is trained on.
    pub expert_stop: [f32; 3],
    /// The policy's raw steer, throttle, brake (none when it did not run).
    pub raw: Option<[f32; 3]>,
    /// Its stop intentions: light, pedestrian, vehicle.
    pub stop: Option<[f32; 3]>,
    /// The CCM's next speed for its raw controls, m/s.
    pub ccm: Option<f32>,
    /// The guarded steer, throttle, brake.
    pub guarded: [f32; 3],
    /// The guard's mode.
    pub mode: &'static str,
    /// Fault bits.
    pub faults: u16,
    /// Intervention bits.
    pub interventions: u8,
    /// Red lights crossed so far.
    pub red_lights: u32,
}

/// Where the loop's products go: the CAN log, the trace, the camera.
pub trait Sink {
    /// A frame on the bus at `at_us`, either way.
    fn can(&mut self, _at_us: u64, _frame: &CanFrame) {}
    /// One tick.
    fn tick(&mut self, _row: &TraceRow) {}
    /// A camera frame, as the runtime was handed it, with the world it shows.
    fn camera(&mut self, _at_us: u64, _shot: &Shot<'_>) {}
    /// A tick's policy output (its attention maps) and command, for the
    /// explanations; after the camera frame it ran on.
    fn explain(&mut self, _at_us: u64, _out: &PolicyOutput, _command: Command) {}
}

/// A camera frame and the world at the instant it was taken.
pub struct Shot<'a> {
    /// The frame, as the runtime is handed it.
    pub frame: &'a Frame,
    /// The episode at that instant.
    pub episode: &'a Episode<'a>,
    /// The shadow expert's decision there: the labels collection would
    /// have written for this frame.
    pub expert: &'a Decision,
    /// The controls the car is under (the last drive command read).
    pub applied: Control,
}

/// A sink that keeps nothing.
pub struct NoSink;

impl Sink for NoSink {}

/// What an oracle policy answers with, from the world's state: the
/// bridge sets it before each camera frame ([`Oracle::observe`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OracleKind {
    /// The expert (privileged: the route, the lights, the traffic).
    Expert,
    /// Never moves: every output zero.
    Still,
    /// Full right lock at a third throttle: off the road.
    Kerb,
    /// The expert's steering at a steady 20 km/h, stopping for nothing.
    RedRunner,
}

impl OracleKind {
    /// Every kind.
    pub const ALL: [OracleKind; 4] = [
        OracleKind::Expert,
        OracleKind::Still,
        OracleKind::Kerb,
        OracleKind::RedRunner,
    ];

    /// Its name.
    pub const fn name(self) -> &'static str {
        match self {
            OracleKind::Expert => "expert",
            OracleKind::Still => "still",
            OracleKind::Kerb => "kerb",
            OracleKind::RedRunner => "red-runner",
        }
    }

    /// The kind named `s`.
    pub fn parse(s: &str) -> Option<OracleKind> {
        OracleKind::ALL.into_iter().find(|k| k.name() == s)
    }

    /// Its output in `ep` now.
    pub fn decide(self, ep: &Episode<'_>) -> PolicyOutput {
        let mut out = PolicyOutput::default();
        match self {
            OracleKind::Still => {}
            OracleKind::Kerb => {
                out.steer = 1.0;
                out.throttle = 0.35;
            }
            OracleKind::Expert => {
                let d = Expert.decide(ep);
                out.steer = d.control.steer as f32;
                out.throttle = d.control.throttle as f32;
                out.brake = d.control.brake as f32;
                out.stop = [
                    (1.0 - d.stop_traffic_lights) as f32,
                    (1.0 - d.stop_pedestrian) as f32,
                    (1.0 - d.stop_vehicle) as f32,
                ];
            }
            OracleKind::RedRunner => {
                let d = Expert.decide(ep);
                out.steer = d.control.steer as f32;
                let err = 20.0 / 3.6 - ep.ego.speed;
                out.throttle = (0.3 * err).clamp(0.0, 0.75) as f32;
            }
        }
        out
    }
}

/// A policy that answers with what its [`OracleKind`] decided from the
/// world (its shared cell, set by the bridge before each camera frame).
/// Its CCM is [`crate::model::policy::point_mass_next_speed`].
pub struct Oracle {
    kind: OracleKind,
    out: Rc<Cell<PolicyOutput>>,
}

impl Oracle {
    /// An oracle of `kind`, and the cell the bridge writes.
    pub fn new(kind: OracleKind) -> Oracle {
        Oracle {
            kind,
            out: Rc::new(Cell::new(PolicyOutput::default())),
        }
    }

    /// The observer the bridge calls with the world before each frame.
    pub fn observer(&self) -> impl FnMut(&Episode<'_>) + use<> {
        let (kind, out) = (self.kind, Rc::clone(&self.out));
        move |ep| out.set(kind.decide(ep))
    }
}

impl Policy for Oracle {
    fn step(
        &mut self,
        _input: &PolicyInput<'_>,
        out: &mut PolicyOutput,
    ) -> Result<(), PolicyError> {
        *out = self.out.get();
        Ok(())
    }

    fn next_speed(
        &mut self,
        _steer: f32,
        throttle: f32,
        brake: f32,
        speed: f32,
    ) -> Result<f32, PolicyError> {
        Ok(crate::model::policy::point_mass_next_speed(
            throttle, brake, speed,
        ))
    }

    fn has_branch(&self, _command: Command) -> bool {
        true
    }
}

/// The world as the vehicle: the episode, its camera and its judge, on a
/// clock the caller passes in (µs from the episode's start). The lockstep
/// loop ([`drive`]) and the simulator on a real bus (`statedrive sim
/// --world`) both run it: [`Live::advance`] steps the world every
/// [`STEP_US`] under the last drive command read ([`Live::command`]),
/// [`Live::camera`] renders the frame due, [`Live::signals`] is what the
/// vehicle reports, [`Live::score`] what came of it.
pub struct Live<'t> {
    ep: Episode<'t>,
    statics: &'t [Solid],
    renderer: Renderer,
    frame: Frame,
    camera_us: u64,
    next_camera: u64,
    next_step: u64,
    command: Option<DriveCommand>,
    timeout: f64,
    route_m: f64,
    outcome: Option<Outcome>,
    still_us: u64,
    inertia_at: Option<f64>,
    invasions: (u32, u32),
    over: (bool, bool),
    max: (f64, f64),
    distance: f64,
    shadow: Decision,
}

impl<'t> Live<'t> {
    /// `scenario` in `town` (its `statics`: the buildings), seen by `camera`
    /// at `camera_hz`.
    pub fn new(
        town: &'t Town,
        statics: &'t [Solid],
        scenario: &Scenario,
        camera: Camera,
        camera_hz: f64,
    ) -> Live<'t> {
        let (vehicles, pedestrians) = scenario.density.counts(town.id);
        let route_m = scenario.route.length(town);
        Live {
            ep: Episode::new(
                town,
                scenario.route.clone(),
                vehicles,
                pedestrians,
                scenario.seed,
                statics,
            ),
            statics,
            renderer: Renderer::new(camera, town.id, &scenario.weather),
            frame: Frame::new(&camera),
            camera_us: (1e6 / camera_hz).round().max(1.0) as u64,
            next_camera: 0,
            next_step: STEP_US,
            command: None,
            timeout: timeout_s(route_m).min(scenario.time_limit_s.unwrap_or(f64::INFINITY)),
            route_m,
            outcome: None,
            still_us: 0,
            inertia_at: None,
            invasions: (0, 0),
            over: (false, false),
            max: (0.0, 0.0),
            distance: 0.0,
            shadow: Decision::default(),
        }
    }

    /// The shadow expert's decision for the state the car was in when the
    /// last camera frame was taken.
    pub fn shadow(&self) -> &Decision {
        &self.shadow
    }

    /// The episode.
    pub fn episode(&self) -> &Episode<'t> {
        &self.ep
    }

    /// How it ended, once it has.
    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    /// The next time the world has something to do: a step or a frame, µs.
    pub fn next_event(&self) -> u64 {
        self.next_step.min(self.next_camera)
    }

    /// What the vehicle reports now: its speed and the planner's command.
    pub fn signals(&self) -> VehicleSignals {
        VehicleSignals {
            speed: self.ep.ego.speed.max(0.0),
            nav: self.ep.command(),
            ..VehicleSignals::default()
        }
    }

    /// A drive command the vehicle read: it applies from the next step.
    pub fn command(&mut self, c: DriveCommand) {
        self.command = Some(c);
    }

    /// Step the world up to `now` (every step due, under the last command
    /// read); the outcome once the episode has ended (then nothing moves).
    pub fn advance(&mut self, now: u64) -> Option<Outcome> {
        while self.outcome.is_none() && now >= self.next_step {
            self.step();
            self.next_step += STEP_US;
        }
        self.outcome
    }

    /// The controls the car is under: the last drive command read, as the
    /// vehicle applies it (no throttle unless engaged, all in range).
    pub fn applied(&self) -> Control {
        self.command.map_or(Control::default(), |c| Control {
            steer: finite(c.steer).clamp(-1.0, 1.0),
            throttle: if c.engaged {
                finite(c.throttle).clamp(0.0, 1.0)
            } else {
                0.0
            },
            brake: finite(c.brake).clamp(0.0, 1.0),
        })
    }

    /// The last camera frame with the world it shows.
    pub fn shot(&self) -> Shot<'_> {
        Shot {
            frame: &self.frame,
            episode: &self.ep,
            expert: &self.shadow,
            applied: self.applied(),
        }
    }

    fn step(&mut self) {
        let control = self.applied();
        let ep = &mut self.ep;
        let before = [ep.ego.pose.x, ep.ego.pose.y];
        ep.step(&control, STEP_US as f64 / 1e6);
        self.distance += (ep.ego.pose.x - before[0]).hypot(ep.ego.pose.y - before[1]);
        let m = ep.measurements;
        self.max.0 = self.max.0.max(m.intersection_otherlane);
        self.max.1 = self.max.1.max(m.intersection_offroad);
        let now = (
            m.intersection_otherlane > OTHERLANE_THRESHOLD,
            m.intersection_offroad > OFFROAD_THRESHOLD,
        );
        self.invasions.0 += u32::from(now.0 && !self.over.0);
        self.invasions.1 += u32::from(now.1 && !self.over.1);
        self.over = now;
        let d = Expert.decide(ep);
        let free =
            d.stop_traffic_lights >= 1.0 && d.stop_pedestrian >= 1.0 && d.stop_vehicle >= 1.0;
        self.still_us = if ep.ego.speed < STILL_SPEED && free {
            self.still_us + STEP_US
        } else {
            0
        };
        if self.still_us as f64 >= INERTIA_S * 1e6 && self.inertia_at.is_none() {
            self.inertia_at = Some(ep.time);
        }
        self.outcome = if m.collided() {
            Some(Outcome::Collision)
        } else if ep.at_goal() {
            Some(Outcome::Success)
        } else if ep.time >= self.timeout - 1e-9 {
            Some(Outcome::Timeout)
        } else {
            None
        };
    }

    /// The camera frame due at `now`, rendered (`observe` sees the world
    /// first), or `None` when none is due.
    pub fn camera(&mut self, now: u64, observe: &mut dyn FnMut(&Episode<'_>)) -> Option<&Frame> {
        if now < self.next_camera {
            return None;
        }
        self.next_camera = next_on_grid(self.next_camera, self.camera_us, now);
        self.shadow = Expert.decide(&self.ep);
        observe(&self.ep);
        let ep = &self.ep;
        let pose = ep.ego.pose;
        let solids: [&[Solid]; 3] = [
            self.statics,
            ep.traffic.lights.solids(),
            ep.traffic.solids(),
        ];
        self.renderer
            .render(ep.town, &pose, &solids, ep.tick, &mut self.frame);
        Some(&self.frame)
    }

    /// The score so far (the final one once [`Live::outcome`] is set; a
    /// time-out before that). The runtime's part (ticks, guard) is zero:
    /// the caller that sees the runtime fills it in.
    pub fn score(&self) -> Score {
        let ep = &self.ep;
        let m = ep.measurements;
        let outcome = self.outcome.unwrap_or(Outcome::Timeout);
        Score {
            outcome,
            collision: m.collision_kind().map(str::to_string),
            inertia: self.inertia_at.is_some(),
            inertia_at_s: self.inertia_at,
            time_s: ep.time,
            timeout_s: self.timeout,
            route_m: self.route_m,
            completion: if outcome == Outcome::Success {
                1.0
            } else {
                (1.0 - ep.remaining() / self.route_m.max(1e-9)).clamp(0.0, 1.0)
            },
            distance_m: self.distance,
            red_lights: m.red_lights,
            lights_crossed: m.lights_crossed,
            lane_invasions: self.invasions.0,
            sidewalk_invasions: self.invasions.1,
            otherlane_max: self.max.0,
            offroad_max: self.max.1,
            impulse: [
                m.collision_vehicles,
                m.collision_pedestrians,
                m.collision_other,
            ],
            ticks: 0,
            engaged_ticks: 0,
            disengagements: 0,
            guard_inertia_events: 0,
            interventions: Vec::new(),
            faults: Vec::new(),
            vehicle_frames: 0,
            drive_frames: 0,
            bad_runtime_frames: 0,
            rx_rejects: 0,
            shadow: ShadowScore::default(),
        }
    }
}

/// Drive one episode of `scenario` in `town` (its `statics`: the
/// buildings) through a runtime running `policy` on `iface`; `observe`
/// sees the world before each camera frame (an [`Oracle`]'s observer, or
/// nothing); `sink` gets the bus, the ticks and the frames.
pub fn drive<P: Policy>(
    town: &Town,
    statics: &[Solid],
    scenario: &Scenario,
    policy: P,
    iface: &Interface,
    observe: &mut dyn FnMut(&Episode<'_>),
    sink: &mut dyn Sink,
) -> Score {
    let camera = Camera::carla100_central();
    let size = (camera.width as usize, camera.height as usize);
    let rt = Runtime::new(policy, iface.cfg, iface.db.clone(), iface.map.clone(), size);
    // The driver engages whenever the guard is out of control: the score
    // counts the disengagements.
    let mut driver = Driver::new(rt, Engage::Always);
    let mut world = World {
        live: Live::new(town, statics, scenario, camera, CAMERA_HZ),
        sender: VehicleSender::new(iface.db.clone(), iface.map.clone()),
        receiver: VehicleReceiver::new(iface.db.clone(), iface.map.clone()),
        observe,
        sink,
        seq: 0,
        shadow: ShadowTally::default(),
        vehicle_frames: 0,
    };
    // The world's side never fails: it ends when the episode does.
    let Ok(()) = lockstep(&mut driver, &mut world, u64::MAX);
    let rs = world.receiver.stats();
    let tally = driver.tally();
    Score {
        ticks: tally.ticks,
        engaged_ticks: tally.engaged,
        disengagements: tally.disengagements,
        guard_inertia_events: tally.inertia_events,
        interventions: Interventions::ALL
            .iter()
            .zip(tally.interventions)
            .map(|((_, n), k)| (n.to_string(), k))
            .collect(),
        faults: Faults::ALL
            .iter()
            .zip(tally.faults)
            .filter(|(_, k)| *k > 0)
            .map(|((_, n), k)| (n.to_string(), k))
            .collect(),
        vehicle_frames: world.vehicle_frames,
        drive_frames: rs.drive,
        bad_runtime_frames: rs.bad_checksums + rs.counter_errors,
        rx_rejects: driver.runtime().rx().rejects.total(),
        shadow: world.shadow.score(),
        ..world.live.score()
    }
}

/// The world as the lockstep loop's vehicle side: it moves first, under
/// the last command the vehicle read, then sends its CAN frames and the
/// camera frame due; the runtime's drive commands are read back by the
/// vehicle-side receiver; every tick goes to the sink as a trace row.
struct World<'a, 't> {
    live: Live<'t>,
    sender: VehicleSender,
    receiver: VehicleReceiver,
    observe: &'a mut dyn FnMut(&Episode<'_>),
    sink: &'a mut dyn Sink,
    seq: u64,
    shadow: ShadowTally,
    vehicle_frames: u64,
}

impl Vehicle for World<'_, '_> {
    type Error = core::convert::Infallible;

    fn next_event_us(&self) -> u64 {
        self.live.next_event().min(self.sender.next_due_us())
    }

    fn step(
        &mut self,
        t: u64,
        send: &mut dyn FnMut(Input<'_>),
    ) -> Result<ControlFlow<()>, Self::Error> {
        if self.live.advance(t).is_some() {
            return Ok(ControlFlow::Break(()));
        }
        let (sink, frames) = (&mut *self.sink, &mut self.vehicle_frames);
        self.sender
            .poll(t, &self.live.signals(), |_| Tamper::default(), &mut |f| {
                sink.can(t, &f);
                *frames += 1;
                send(Input::Can(&f));
            });
        if self.live.camera(t, &mut *self.observe).is_some() {
            let shot = self.live.shot();
            self.sink.camera(t, &shot);
            // The frame is the runtime's own size: it cannot be refused.
            send(Input::Camera {
                rgb: &shot.frame.rgb,
                seq: self.seq,
            });
            self.seq += 1;
        }
        Ok(ControlFlow::Continue(()))
    }

    fn receive(&mut self, t: u64, f: &CanFrame) {
        self.sink.can(t, f);
        if let FromRuntime::Drive { command: c, .. } = self.receiver.read(f) {
            self.live.command(c);
        }
    }

    fn tick(&mut self, t: u64, out: &TickOutput, _wall_us: u64) {
        let g = out.guard;
        let ep = self.live.episode();
        let d = self.live.shadow();
        let expert = [d.control.steer, d.control.throttle, d.control.brake].map(|v| v as f32);
        let expert_stop =
            [d.stop_traffic_lights, d.stop_pedestrian, d.stop_vehicle].map(|v| (1.0 - v) as f32);
        let time = t as f64 / 1e6;
        if let (Some(p), Mode::Engaged) = (out.policy, g.mode) {
            self.shadow.add(
                time,
                [p.steer, p.throttle, p.brake],
                p.stop,
                expert,
                expert_stop,
            );
        }
        if let Some(p) = &out.policy {
            self.sink.explain(t, p, out.command);
        }
        let s = out.state;
        self.sink.tick(&TraceRow {
            time,
            speed: ep.ego.speed,
            at: [ep.ego.pose.x, ep.ego.pose.y],
            nav: ep.command(),
            state: [s.speed, s.steer, s.throttle, s.brake],
            expert,
            expert_stop,
            raw: out.policy.map(|p| [p.steer, p.throttle, p.brake]),
            stop: out.policy.map(|p| p.stop),
            ccm: out.ccm_next_speed,
            guarded: [g.command.steer(), g.command.throttle(), g.command.brake()],
            mode: g.mode.name(),
            faults: g.faults.0,
            interventions: g.interventions.0,
            red_lights: ep.measurements.red_lights,
        });
    }
}

/// `v`, or 0 when it is not finite (a decoded signal that did not read).
fn finite(v: f64) -> f64 {
    if v.is_finite() { v } else { 0.0 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::draw::{Draw, stream};
    use crate::world::episode::draw_route;
    use crate::world::render::buildings;
    use crate::world::town::TownId;

    fn iface() -> Interface {
        let db = Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
        let map = VehicleMapping::parse(statedrive_can::STATEDRIVE_MAPPING, &db).unwrap();
        Interface {
            cfg: VehicleConfig::default(),
            db,
            map,
        }
    }

    /// The first route drawn from `seed` between `min` and `max` m long.
    fn route(town: &Town, seed: u64, min: f64, max: f64) -> Route {
        let mut d = Draw::new(seed, stream::ROUTES);
        loop {
            let r = draw_route(town, &mut d, min).unwrap();
            if r.length(town) <= max {
                return r;
            }
        }
    }

    fn run(kind: OracleKind, town: &Town, scenario: &Scenario) -> Score {
        let statics = buildings(town);
        let oracle = Oracle::new(kind);
        let mut observe = oracle.observer();
        drive(
            town,
            &statics,
            scenario,
            oracle,
            &iface(),
            &mut observe,
            &mut NoSink,
        )
    }

    fn scenario(town: &Town, seed: u64, density: Density) -> Scenario {
        Scenario {
            route: route(town, seed, 150.0, 400.0),
            weather: Weather::ALL[0],
            density,
            seed,
            time_limit_s: None,
        }
    }

    #[test]
    fn the_expert_reaches_the_goal_through_the_runtime_without_an_infraction() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        for seed in [1, 15] {
            let s = run(
                OracleKind::Expert,
                &town,
                &scenario(&town, seed, Density::Empty),
            );
            assert_eq!(s.outcome, Outcome::Success, "{s:?}");
            assert_eq!(
                (s.red_lights, s.lane_invasions, s.sidewalk_invasions),
                (0, 0, 0),
                "{s:?}"
            );
            assert!(!s.inertia && s.completion == 1.0, "{s:?}");
            assert_eq!(s.disengagements, 0, "{s:?}");
            assert_eq!((s.bad_runtime_frames, s.rx_rejects), (0, 0), "{s:?}");
            assert!(s.distance_m > 0.9 * s.route_m, "{s:?}");
            // A drive command every 50 ms, from the first tick on.
            let expected = s.time_s / 0.05;
            assert!((s.drive_frames as f64 - expected).abs() < 3.0, "{s:?}");
            assert!(s.engaged_ticks + 5 >= s.ticks, "engaged throughout: {s:?}");
            // The shadow expert sees the state the oracle decided on.
            assert!(s.shadow.ticks + 5 >= s.ticks, "{s:?}");
            assert!(s.shadow.mae.iter().all(|&e| e < 1e-6), "{:?}", s.shadow);
            assert!(
                s.shadow.stop_mae.iter().all(|&e| e < 1e-6),
                "{:?}",
                s.shadow
            );
            assert_eq!(s.shadow.diverged_at_s, None);
        }
    }

    #[test]
    fn a_car_that_never_moves_times_out_with_inertia_at_eight_seconds() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let sc = scenario(&town, 1, Density::Empty);
        let s = run(OracleKind::Still, &town, &sc);
        assert_eq!(s.outcome, Outcome::Timeout, "{s:?}");
        assert!((s.time_s - timeout_s(sc.route.length(&town))).abs() < 0.06);
        assert!(s.inertia, "{s:?}");
        let at = s.inertia_at_s.unwrap();
        assert!((INERTIA_S - 0.01..INERTIA_S + 0.2).contains(&at), "{at}");
        assert!(s.completion < 0.01 && s.distance_m < 0.5, "{s:?}");
        // The expert would have driven off at once (0.75 throttle at rest):
        // the car left it on its first engaged tick.
        let left = s.shadow.diverged_at_s.expect("diverged");
        assert!(left < 1.0, "{:?}", s.shadow);
        assert!(s.shadow.mae[1] > 0.5, "{:?}", s.shadow);
    }

    #[test]
    fn steering_into_the_kerb_ends_off_the_road_in_a_collision() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let s = run(OracleKind::Kerb, &town, &scenario(&town, 1, Density::Empty));
        assert_eq!(s.outcome, Outcome::Collision, "{s:?}");
        assert_eq!(
            s.collision.as_deref(),
            Some("other"),
            "a building or a pole: {s:?}"
        );
        assert!(
            s.sidewalk_invasions >= 1 && s.offroad_max > OFFROAD_THRESHOLD,
            "{s:?}"
        );
        assert!(!s.inertia);
    }

    #[test]
    fn driving_through_red_lights_is_counted_where_the_expert_stops() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let sc = scenario(&town, 15, Density::Empty);
        let runner = run(OracleKind::RedRunner, &town, &sc);
        let expert = run(OracleKind::Expert, &town, &sc);
        assert_eq!(runner.outcome, Outcome::Success, "{runner:?}");
        assert!(runner.red_lights >= 1, "{runner:?}");
        assert_eq!(expert.red_lights, 0, "{expert:?}");
        assert!(
            expert.time_s > runner.time_s + 5.0,
            "the expert waited at the light: {expert:?} {runner:?}"
        );
    }

    /// A policy that says "stop" (a strong light intention) on every tick
    /// while the one inside drives on: incoherent by construction.
    struct SaysStop<P>(P);

    impl<P: Policy> Policy for SaysStop<P> {
        fn step(
            &mut self,
            input: &PolicyInput<'_>,
            out: &mut PolicyOutput,
        ) -> Result<(), PolicyError> {
            self.0.step(input, out)?;
            out.stop = [1.0, 0.0, 0.0];
            Ok(())
        }
        fn next_speed(
            &mut self,
            steer: f32,
            throttle: f32,
            brake: f32,
            speed: f32,
        ) -> Result<f32, PolicyError> {
            self.0.next_speed(steer, throttle, brake, speed)
        }
        fn has_branch(&self, command: Command) -> bool {
            self.0.has_branch(command)
        }
    }

    fn incoherent(s: &Score) -> u64 {
        s.interventions
            .iter()
            .find(|(n, _)| n == "incoherent")
            .map_or(0, |(_, k)| *k)
    }

    #[test]
    fn the_coherency_rule_leaves_the_expert_alone_and_brakes_a_policy_that_says_stop_and_drives_on()
    {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let statics = buildings(&town);
        let sc = scenario(&town, 15, Density::Empty);
        let expert = run(OracleKind::Expert, &town, &sc);
        assert!(
            incoherent(&expert) * 100 <= expert.ticks,
            "at most 1 % of the expert's ticks: {expert:?}"
        );
        let runner = run(OracleKind::RedRunner, &town, &sc);
        let oracle = Oracle::new(OracleKind::RedRunner);
        let mut observe = oracle.observer();
        let liar = drive(
            &town,
            &statics,
            &sc,
            SaysStop(oracle),
            &iface(),
            &mut observe,
            &mut NoSink,
        );
        // Braked each time it gets going (from the third moving tick on: a
        // quarter of its ticks and more), it never gets far.
        assert!(4 * incoherent(&liar) >= liar.ticks, "{liar:?}");
        assert!(
            liar.distance_m < 0.2 * runner.distance_m,
            "{liar:?} {runner:?}"
        );
    }

    /// Every frame on the bus as candump lines, every tick as JSON.
    #[derive(Default)]
    struct Keep {
        can: String,
        ticks: String,
        frames: u64,
    }

    impl Sink for Keep {
        fn can(&mut self, at_us: u64, f: &CanFrame) {
            let _ = statedrive_can::candump::write_frame(&mut self.can, f, at_us, "world0");
            self.can.push('\n');
        }
        fn tick(&mut self, row: &TraceRow) {
            self.ticks.push_str(&serde_json::to_string(row).unwrap());
            self.ticks.push('\n');
        }
        fn camera(&mut self, _at_us: u64, _shot: &Shot<'_>) {
            self.frames += 1;
        }
    }

    #[test]
    fn one_scenario_gives_one_bus_log_one_trace_and_one_score() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let statics = buildings(&town);
        let sc = scenario(&town, 2, Density::Regular);
        let once = || {
            let oracle = Oracle::new(OracleKind::Expert);
            let mut observe = oracle.observer();
            let mut keep = Keep::default();
            let s = drive(
                &town,
                &statics,
                &sc,
                oracle,
                &iface(),
                &mut observe,
                &mut keep,
            );
            (s, keep)
        };
        let (a, ka) = once();
        let (b, kb) = once();
        assert_eq!(a, b);
        assert!(ka.can == kb.can && ka.ticks == kb.ticks);
        assert!(ka.can.lines().count() > 1000 && ka.frames > 100, "{a:?}");
        assert_eq!(ka.frames, a.ticks, "one tick per camera frame");
        // The runtime's drive commands are on the bus with the vehicle's.
        assert!(ka.can.contains(" world0 200#"), "{}", &ka.can[..200]);
    }
}
