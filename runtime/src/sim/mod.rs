//! A vehicle simulator for hardware-in-the-loop tests: the other end of the
//! runtime's CAN bus. Behind the `sim` feature: it is a test tool, not part
//! of the vehicle binary.
//!
//! Owns [`VehicleSim`]: it sends vehicle speed, driver overrides and the
//! navigation command through the one vehicle-side sender
//! ([`statedrive_can::vehicle::VehicleSender`]: each message at its DBC
//! cycle time, counters and checksums, values encoded through the vehicle
//! mapping), reads the runtime's drive commands and status heartbeats
//! through the one vehicle-side receiver
//! ([`statedrive_can::vehicle::VehicleReceiver`]: checksums and counters;
//! the periods here), and integrates a
//! simple vehicle model: `a = 3.5·throttle − 7·brake − 0.02·v` (m/s²) and
//! yaw rate `v·tan(steer·35°)/2.7 m` while the runtime is engaged; a driver
//! holding `cruise` m/s otherwise. Faults are injected on a schedule
//! ([`Fault`]). Time is passed in (µs); the simulator reads no clock and
//! does no I/O: the `statedrive sim` command and the HIL harness put it on
//! a socket, the tests (`tests/sim.rs`) on a manual clock against the
//! [`crate::Runtime`].

use statedrive_can::database::Database;
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::{Binding, VehicleMapping};
use statedrive_can::vehicle::{
    FromRuntime, Tamper, VehicleReceiver, VehicleSender, VehicleSignals,
};

/// Which vehicle message a fault applies to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Message {
    /// Vehicle speed.
    Speed,
    /// Driver overrides.
    Overrides,
    /// Navigation command.
    Nav,
}

/// An injected fault, active in `[from_us, to_us)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fault {
    /// What happens.
    pub kind: FaultKind,
    /// Start, µs.
    pub from_us: u64,
    /// End, µs.
    pub to_us: u64,
}

impl Fault {
    /// Whether the fault is active at `now` (µs).
    pub fn covers(&self, now: u64) -> bool {
        now >= self.from_us && now < self.to_us
    }
}

/// The kinds of fault.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FaultKind {
    /// Do not send this message.
    Drop(Message),
    /// Send it with a wrong checksum.
    CorruptChecksum(Message),
    /// Send it with the counter stuck.
    FreezeCounter(Message),
    /// Send nothing at all.
    Silence,
    /// The driver presses the brake pedal.
    DriverOverride,
    /// The driver holds the engage button (when the mapping binds one).
    EngagePress,
    /// The driver holds the cancel button (when the mapping binds one).
    CancelPress,
    /// Extra frames with bad checksums, `per_ms` of them every millisecond.
    Flood {
        /// Frames per millisecond.
        per_ms: u32,
    },
}

/// What the simulator saw of the runtime.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RuntimeView {
    /// Drive command frames received (valid checksum).
    pub drive_frames: u64,
    /// Receive times of the drive commands, µs (for periods).
    pub drive_times_us: Vec<u64>,
    /// Drive commands and heartbeats with a bad checksum.
    pub bad_checksums: u64,
    /// Drive and status counter steps other than +1.
    pub counter_errors: u64,
    /// Status heartbeats received.
    pub status_frames: u64,
    /// Last heartbeat time, µs.
    pub last_status_us: Option<u64>,
    /// Last drive command: steer, throttle, brake, engaged.
    pub last_drive: Option<[f64; 4]>,
    /// First time a braking, disengaging or non-throttle command arrived
    /// after `watch_from_us` (see [`VehicleSim::watch`]).
    pub first_brake_after_us: Option<u64>,
    /// Drive commands with throttle > 0 while not engaged.
    pub throttle_while_disengaged: u64,
    /// Drive commands with throttle > 0 after `first_brake_after_us`: the
    /// runtime must not throttle again until it is re-engaged, and the
    /// simulator never re-engages it after a watch.
    pub throttle_after_brake: u64,
    /// Last guard state code from the heartbeat.
    pub guard_state: Option<u8>,
    /// First time the commanded steer changed after `watch_from_us`.
    pub first_steer_change_after_us: Option<u64>,
    /// Steer of the last drive command before `watch_from_us`: what the
    /// steer changes from. (The first command after the change may already
    /// carry the new steer, when the runtime answers within one TX slot.)
    pub steer_before_watch: Option<f64>,
    /// Whether the last drive command before `watch_from_us` was engaged:
    /// a scenario that watches a change must start it engaged.
    pub engaged_before_watch: Option<bool>,
    /// The first engaged drive command, µs.
    pub first_engaged_us: Option<u64>,
    /// The first disengaged drive command after `first_engaged_us`, µs.
    pub first_disengaged_after_engaged_us: Option<u64>,
}

/// The drive command's periods as the vehicle saw them, ms (`None` with
/// fewer than two drive commands).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Periods {
    /// The median period (the upper median of an even count).
    pub median: Option<f64>,
    /// The longest.
    pub worst: Option<f64>,
    /// The shortest.
    pub best: Option<f64>,
    /// The worst less the median.
    pub jitter: Option<f64>,
}

impl RuntimeView {
    /// The periods between the drive commands read.
    pub fn drive_periods(&self) -> Periods {
        let mut p: Vec<f64> = self
            .drive_times_us
            .windows(2)
            .map(|w| w[1].saturating_sub(w[0]) as f64 / 1e3)
            .collect();
        p.sort_by(f64::total_cmp);
        let median = p.get(p.len() / 2).copied();
        let worst = p.last().copied();
        Periods {
            median,
            worst,
            best: p.first().copied(),
            jitter: median.zip(worst).map(|(m, w)| w - m),
        }
    }
}

/// The simulated vehicle.
#[derive(Debug, Clone)]
pub struct VehicleSim {
    /// Forward speed, m/s.
    pub speed: f64,
    /// Heading, rad.
    pub yaw: f64,
    /// The driver's speed when the runtime is not engaged.
    pub cruise: f64,
    /// The navigation command (CARLA code).
    pub nav: u8,
    faults: Vec<Fault>,
    sender: VehicleSender,
    receiver: VehicleReceiver,
    watch_from_us: Option<u64>,
    /// Scheduled navigation changes `(at_us, code)`, in time order.
    nav_changes: Vec<(u64, u8)>,
    /// What the runtime did.
    pub view: RuntimeView,
}

fn binding(map: &VehicleMapping, m: Message) -> Binding {
    match m {
        Message::Speed => map.speed,
        Message::Overrides => map.brake_pedal,
        Message::Nav => map.nav_command,
    }
}

const MESSAGES: [Message; 3] = [Message::Speed, Message::Overrides, Message::Nav];

impl VehicleSim {
    /// A vehicle at `speed` m/s on this interface.
    pub fn new(db: Database, map: VehicleMapping, speed: f64) -> VehicleSim {
        VehicleSim {
            speed,
            yaw: 0.0,
            cruise: speed,
            nav: 2,
            faults: Vec::new(),
            receiver: VehicleReceiver::new(db.clone(), map.clone()),
            sender: VehicleSender::new(db, map),
            watch_from_us: None,
            nav_changes: Vec::new(),
            view: RuntimeView::default(),
        }
    }

    /// Schedule a fault.
    pub fn inject(&mut self, fault: Fault) {
        self.faults.push(fault);
    }

    /// Change the navigation command (CARLA code) to `code` at `at_us`.
    pub fn change_nav(&mut self, at_us: u64, code: u8) {
        self.nav_changes.push((at_us, code));
        self.nav_changes.sort_unstable();
    }

    /// Record the first braking command from `t_us` on (e.g. the last speed frame).
    pub fn watch(&mut self, t_us: u64) {
        self.watch_from_us = Some(t_us);
        self.view.first_brake_after_us = None;
        self.view.throttle_after_brake = 0;
        self.view.first_steer_change_after_us = None;
        self.view.steer_before_watch = None;
        self.view.engaged_before_watch = None;
    }

    fn active(&self, now: u64, pred: impl Fn(&FaultKind) -> bool) -> bool {
        self.faults.iter().any(|f| f.covers(now) && pred(&f.kind))
    }

    /// Every vehicle frame due at `now` (µs), faults applied, into `out`.
    pub fn due_frames(&mut self, now: u64, out: &mut impl FnMut(CanFrame)) {
        while let Some(&(at, code)) = self.nav_changes.first()
            && at <= now
        {
            self.nav = code;
            self.nav_changes.remove(0);
        }
        let signals = VehicleSignals {
            speed: self.speed.max(0.0),
            brake_pedal: self.active(now, |k| matches!(k, FaultKind::DriverOverride)),
            accel_pedal: false,
            steer_override: false,
            nav: self.nav.clamp(2, 5),
            engage: self.active(now, |k| matches!(k, FaultKind::EngagePress)),
            disengage: self.active(now, |k| matches!(k, FaultKind::CancelPress)),
        };
        let silent = self.active(now, |k| matches!(k, FaultKind::Silence));
        let map = self.sender.mapping();
        let messages = MESSAGES.map(|m| (m, binding(map, m).message));
        let speed_message = map.speed.message;
        let faults = &self.faults;
        let tamper = |mi: usize| {
            let on = |kind: &dyn Fn(Message) -> FaultKind| {
                messages
                    .iter()
                    .filter(|(_, i)| *i == mi)
                    .any(|(m, _)| faults.iter().any(|f| f.covers(now) && f.kind == kind(*m)))
            };
            Tamper {
                drop: silent || on(&FaultKind::Drop),
                corrupt_checksum: on(&FaultKind::CorruptChecksum),
                freeze_counter: on(&FaultKind::FreezeCounter),
            }
        };
        self.sender.poll(now, &signals, tamper, out);
        let flood: u32 = self
            .faults
            .iter()
            .filter(|f| f.covers(now))
            .filter_map(|f| match f.kind {
                FaultKind::Flood { per_ms } => Some(per_ms),
                _ => None,
            })
            .sum();
        for _ in 0..flood {
            if let Some(f) = self.sender.encode(speed_message, &signals, 0, true) {
                out(f);
            }
        }
    }

    /// Take one frame from the runtime.
    pub fn on_frame(&mut self, f: &CanFrame, now: u64) {
        let (command, counter_ok) = match self.receiver.read(f) {
            FromRuntime::Drive {
                command,
                counter_ok,
            } => (command, counter_ok),
            FromRuntime::Status {
                guard_state,
                counter_ok,
            } => {
                self.view.counter_errors += u64::from(!counter_ok);
                self.view.status_frames += 1;
                self.view.last_status_us = Some(now);
                self.view.guard_state = guard_state;
                return;
            }
            FromRuntime::BadChecksum => {
                self.view.bad_checksums += 1;
                return;
            }
            FromRuntime::Other => return,
        };
        self.view.counter_errors += u64::from(!counter_ok);
        let d = [
            command.steer,
            command.throttle,
            command.brake,
            if command.engaged { 1.0 } else { 0.0 },
        ];
        self.view.drive_frames += 1;
        self.view.drive_times_us.push(now);
        if d[3] >= 0.5 && self.view.first_engaged_us.is_none() {
            self.view.first_engaged_us = Some(now);
        }
        if d[3] < 0.5
            && self.view.first_engaged_us.is_some()
            && self.view.first_disengaged_after_engaged_us.is_none()
        {
            self.view.first_disengaged_after_engaged_us = Some(now);
        }
        if d[3] < 0.5 && d[1] > 0.0 {
            self.view.throttle_while_disengaged += 1;
        }
        match self.watch_from_us {
            Some(from) if now < from => {
                self.view.engaged_before_watch = Some(d[3] >= 0.5);
                self.view.steer_before_watch = Some(d[0]);
            }
            Some(_) => {
                if let Some(s0) = self.view.steer_before_watch
                    && (d[0] - s0).abs() > 1e-3
                    && self.view.first_steer_change_after_us.is_none()
                {
                    self.view.first_steer_change_after_us = Some(now);
                }
            }
            None => {}
        }
        if self.view.first_brake_after_us.is_some() && d[1] > 0.0 {
            self.view.throttle_after_brake += 1;
        }
        if let Some(from) = self.watch_from_us
            && now >= from
            && self.view.first_brake_after_us.is_none()
            && d[1] == 0.0
            && (d[2] > 0.0 || d[3] < 0.5)
        {
            self.view.first_brake_after_us = Some(now);
        }
        self.view.last_drive = Some(d);
    }

    /// Move the vehicle `dt` seconds on.
    pub fn integrate(&mut self, dt: f64) {
        let engaged = self.view.last_drive.is_some_and(|d| d[3] >= 0.5);
        match self.view.last_drive {
            Some([steer, throttle, brake, _]) if engaged => {
                let a = 3.5 * throttle - 7.0 * brake - 0.02 * self.speed;
                self.speed = (self.speed + a * dt).max(0.0);
                self.yaw += self.speed * (steer * 35f64.to_radians()).tan() / 2.7 * dt;
            }
            _ => {
                // The driver: back to cruise at 1 m/s².
                let dv = (self.cruise - self.speed).clamp(-dt, dt);
                self.speed += dv;
            }
        }
    }
}

/// The simulator against a [`crate::Runtime`] on a manual clock: the
/// vehicle side of [`crate::driver::lockstep`], stepping every millisecond
/// (the vehicle model integrated over each), with a camera of fixed pixels
/// every `camera_period_us`; each tick's mode and faults are kept. The HIL
/// tests on a manual clock (`tests/sim.rs`) run it; `statedrive sim` puts
/// the same [`VehicleSim`] on a socket instead.
pub struct Bench {
    /// The vehicle.
    pub sim: VehicleSim,
    /// Every tick: time, the guard's mode, its faults.
    pub ticks: Vec<(
        u64,
        crate::control::guard::Mode,
        crate::control::guard::Faults,
    )>,
    camera_period_us: u64,
    pixels: Vec<u8>,
    next_us: u64,
    next_camera_us: u64,
    last_us: Option<u64>,
}

/// The bench's step, µs.
const BENCH_STEP_US: u64 = 1000;

impl Bench {
    /// `sim`, and a camera of `size` (RGB24, all zeros) every
    /// `camera_period_us` from time 0.
    pub fn new(sim: VehicleSim, size: (usize, usize), camera_period_us: u64) -> Bench {
        Bench {
            sim,
            ticks: Vec::new(),
            camera_period_us: camera_period_us.max(1),
            pixels: vec![0; size.0.saturating_mul(size.1).saturating_mul(3)],
            next_us: 0,
            next_camera_us: 0,
            last_us: None,
        }
    }
}

impl crate::driver::Vehicle for Bench {
    type Error = core::convert::Infallible;

    fn next_event_us(&self) -> u64 {
        self.next_us
    }

    fn step(
        &mut self,
        t: u64,
        send: &mut dyn FnMut(crate::driver::Input<'_>),
    ) -> Result<core::ops::ControlFlow<()>, Self::Error> {
        // The vehicle moves over the step that ended now, under the last
        // drive command it read.
        if let Some(last) = self.last_us {
            self.sim.integrate(t.saturating_sub(last) as f64 / 1e6);
        }
        self.last_us = Some(t);
        self.sim
            .due_frames(t, &mut |f| send(crate::driver::Input::Can(&f)));
        if t >= self.next_camera_us {
            send(crate::driver::Input::Camera {
                rgb: &self.pixels,
                seq: t / self.camera_period_us,
            });
            self.next_camera_us += self.camera_period_us;
        }
        if t >= self.next_us {
            self.next_us = t + BENCH_STEP_US;
        }
        Ok(core::ops::ControlFlow::Continue(()))
    }

    fn receive(&mut self, t: u64, f: &CanFrame) {
        self.sim.on_frame(f, t);
    }

    fn tick(&mut self, t: u64, out: &crate::control::TickOutput, _wall_us: u64) {
        self.ticks.push((t, out.guard.mode, out.guard.faults));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn drive_periods_are_median_worst_best_and_their_jitter() {
        let mut v = RuntimeView::default();
        assert_eq!(v.drive_periods(), Periods::default());
        v.drive_times_us = vec![0, 50_000, 100_000, 170_000, 220_000];
        let p = v.drive_periods();
        // Periods 50, 50, 70, 50 ms.
        assert_eq!(p.median, Some(50.0));
        assert_eq!(p.worst, Some(70.0));
        assert_eq!(p.best, Some(50.0));
        assert_eq!(p.jitter, Some(20.0));
    }
}
