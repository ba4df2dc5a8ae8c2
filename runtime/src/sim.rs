//! A vehicle simulator for hardware-in-the-loop tests: the other end of the
//! runtime's CAN bus.
//!
//! Owns [`VehicleSim`]: it sends vehicle speed, driver overrides and the
//! navigation command at their DBC cycle times with valid counters and
//! checksums (encoded through the same vehicle mapping as the runtime reads
//! them), reads the runtime's drive commands and status heartbeats (checking
//! their checksums, counters and periods), and integrates a simple vehicle
//! model: `a = 3.5·throttle − 7·brake − 0.02·v` (m/s²) and yaw rate
//! `v·tan(steer·35°)/2.7 m` while the runtime is engaged; a driver holding
//! `cruise` m/s otherwise. Faults are injected on a schedule ([`Fault`]).
//! Time is passed in (µs); the simulator reads no clock and does no I/O: the
//! `statedrive sim` command and the HIL harness put it on a socket.

use statedrive_can::database::Database;
use statedrive_can::e2e::{self, CounterCheck, CounterStep};
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::{Binding, VehicleMapping};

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
    /// Drive commands with a bad checksum.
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
}

/// The simulated vehicle.
#[derive(Debug, Clone)]
pub struct VehicleSim {
    db: Database,
    map: VehicleMapping,
    /// Forward speed, m/s.
    pub speed: f64,
    /// Heading, rad.
    pub yaw: f64,
    /// The driver's speed when the runtime is not engaged.
    pub cruise: f64,
    /// The navigation command (CARLA code).
    pub nav: u8,
    faults: Vec<Fault>,
    counters: [u8; 3],
    next_due_us: [u64; 3],
    periods_us: [u64; 3],
    drive_check: CounterCheck,
    status_check: CounterCheck,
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
        let period = |m: Message| {
            u64::from(
                db.messages()[binding(&map, m).message]
                    .cycle_time_ms
                    .unwrap_or(100),
            ) * 1000
        };
        let periods_us = MESSAGES.map(period);
        let bits = |i: usize| {
            let m = &db.messages()[i];
            m.counter.map_or(4, |c| m.signals[c].size)
        };
        let (d, s) = (bits(map.drive_message()), bits(map.status_message()));
        VehicleSim {
            speed,
            yaw: 0.0,
            cruise: speed,
            nav: 2,
            faults: Vec::new(),
            counters: [0; 3],
            next_due_us: [0; 3],
            periods_us,
            drive_check: CounterCheck::new(d, 0),
            status_check: CounterCheck::new(s, 0),
            watch_from_us: None,
            nav_changes: Vec::new(),
            view: RuntimeView::default(),
            db,
            map,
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

    fn encode(&mut self, which: usize, now: u64, corrupt: bool, freeze: bool) -> Option<CanFrame> {
        let m = MESSAGES[which];
        let b = binding(&self.map, m);
        let msg = &self.db.messages()[b.message];
        let mut data = [0u8; 8];
        let p = &mut data[..usize::from(msg.dlc)];
        match m {
            Message::Speed => {
                let _ = self.map.speed.write(&self.db, p, self.speed.max(0.0));
            }
            Message::Overrides => {
                let pressed = self.active(now, |k| matches!(k, FaultKind::DriverOverride));
                let _ = self
                    .map
                    .brake_pedal
                    .write(&self.db, p, if pressed { 1.0 } else { 0.0 });
            }
            Message::Nav => {
                if let Some(v) = self.map.nav_value(self.nav.clamp(2, 5)) {
                    let _ = self.map.nav_command.write_dbc(&self.db, p, v as f64);
                }
            }
        }
        e2e::protect(msg, p, self.counters[which]);
        if !freeze {
            self.counters[which] = self.counters[which].wrapping_add(1);
        }
        if corrupt && let Some(ci) = msg.checksum {
            let s = &msg.signals[ci];
            let byte = usize::from(s.start_bit / 8);
            p[byte] ^= 0x5A;
        }
        CanFrame::new(msg.id, msg.extended, p)
    }

    /// Every vehicle frame due at `now` (µs), faults applied, into `out`.
    pub fn due_frames(&mut self, now: u64, out: &mut impl FnMut(CanFrame)) {
        while let Some(&(at, code)) = self.nav_changes.first()
            && at <= now
        {
            self.nav = code;
            self.nav_changes.remove(0);
        }
        let silent = self.active(now, |k| matches!(k, FaultKind::Silence));
        for (which, m) in MESSAGES.into_iter().enumerate() {
            if now < self.next_due_us[which] {
                continue;
            }
            self.next_due_us[which] = now + self.periods_us[which];
            if silent || self.active(now, |k| *k == FaultKind::Drop(m)) {
                continue;
            }
            let corrupt = self.active(now, |k| *k == FaultKind::CorruptChecksum(m));
            let freeze = self.active(now, |k| *k == FaultKind::FreezeCounter(m));
            if let Some(f) = self.encode(which, now, corrupt, freeze) {
                out(f);
            }
        }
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
            if let Some(f) = self.encode(0, now, true, true) {
                out(f);
            }
        }
    }

    /// Take one frame from the runtime.
    pub fn on_frame(&mut self, f: &CanFrame, now: u64) {
        let Some((mi, msg)) = self.db.by_id(f.id, f.extended) else {
            return;
        };
        let data = f.payload();
        if data.len() != usize::from(msg.dlc) {
            return;
        }
        let cs_ok = e2e::checksum_ok(msg, data) != Some(false);
        let counter = e2e::counter(msg, data);
        if mi == self.map.drive_message() {
            if !cs_ok {
                self.view.bad_checksums += 1;
                return;
            }
            if let Some(c) = counter
                && !matches!(self.drive_check.check(c), CounterStep::Accepted { .. })
            {
                self.view.counter_errors += 1;
            }
            let read = |b: &Binding| b.read(&self.db, data).ok().flatten().unwrap_or(f64::NAN);
            let d = [
                read(&self.map.drive[0]),
                read(&self.map.drive[1]),
                read(&self.map.drive[2]),
                read(&self.map.drive[3]),
            ];
            self.view.drive_frames += 1;
            self.view.drive_times_us.push(now);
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
        } else if mi == self.map.status_message() && cs_ok {
            if let Some(c) = counter
                && !matches!(self.status_check.check(c), CounterStep::Accepted { .. })
            {
                self.view.counter_errors += 1;
            }
            self.view.status_frames += 1;
            self.view.last_status_us = Some(now);
            self.view.guard_state = self.map.status[0]
                .read(&self.db, data)
                .ok()
                .flatten()
                .map(|v| v as u8);
        }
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can_io::{RxStore, TxEncoder};
    use crate::config::VehicleConfig;
    use crate::control::{Controller, TickInput};
    use crate::guard::{Faults, Mode};
    use crate::policy::{PolicyInput, PolicyOutput, ScriptedPolicy};
    use crate::preprocess::Frame;

    fn interface() -> (Database, VehicleMapping) {
        let db = Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
        let map = VehicleMapping::parse(statedrive_can::STATEDRIVE_MAPPING, &db).unwrap();
        (db, map)
    }

    fn go(_: &PolicyInput<'_>) -> PolicyOutput {
        PolicyOutput {
            throttle: 0.4,
            ..PolicyOutput::default()
        }
    }

    /// The runtime and the simulator on an in-memory bus, 1 ms steps, a
    /// 20 Hz camera; returns the simulator and the modes per tick.
    fn hil(
        sim_setup: impl FnOnce(&mut VehicleSim),
        seconds: f64,
    ) -> (VehicleSim, Vec<(u64, Mode, Faults)>) {
        hil_with(go, sim_setup, seconds)
    }

    /// Steer by branch, as `statedrive run --policy scripted:…` does.
    fn by_branch(input: &PolicyInput<'_>) -> PolicyOutput {
        PolicyOutput {
            throttle: 0.4,
            steer: match input.command {
                crate::contract::Command::Left => -0.5,
                _ => 0.0,
            },
            ..PolicyOutput::default()
        }
    }

    fn hil_with(
        policy: fn(&PolicyInput<'_>) -> PolicyOutput,
        sim_setup: impl FnOnce(&mut VehicleSim),
        seconds: f64,
    ) -> (VehicleSim, Vec<(u64, Mode, Faults)>) {
        let (db, map) = interface();
        let mut sim = VehicleSim::new(db.clone(), map.clone(), 5.0);
        sim_setup(&mut sim);
        let mut rx = RxStore::new(db.clone(), map.clone());
        let policy = ScriptedPolicy::new(policy);
        let mut ctl = Controller::new(policy, VehicleConfig::default(), &rx);
        let mut tx = TxEncoder::new();
        let pixels = vec![0u8; 8 * 6 * 3];
        let mut modes = Vec::new();
        let end = (seconds * 1e6) as u64;
        let mut engaged_once = false;
        for now in (0..end).step_by(1000) {
            let mut frames = Vec::new();
            sim.due_frames(now, &mut |f| frames.push(f));
            for f in &frames {
                let _ = rx.handle(f, now);
            }
            if now % 50_000 == 0 {
                let input = TickInput {
                    frame: Frame {
                        width: 8,
                        height: 6,
                        rgb: &pixels,
                    },
                    frame_seq: now / 50_000,
                    frame_at_us: now,
                    engage_request: !engaged_once,
                    io_faults: Faults::NONE,
                };
                let out = ctl.step(&rx, &input, now);
                engaged_once |= out.guard.mode == Mode::Engaged;
                modes.push((now, out.guard.mode, out.guard.faults));
                if let Some(f) = tx.drive(&db, &map, &out.guard.command) {
                    sim.on_frame(&f, now);
                }
                let st = crate::can_io::Status::new(out.guard.mode, out.guard.faults, 0.0, 0);
                if let Some(f) = tx.status(&db, &map, &st) {
                    sim.on_frame(&f, now);
                }
            }
            sim.integrate(0.001);
        }
        (sim, modes)
    }

    #[test]
    fn nominal_drive_engages_and_speeds_up_with_valid_frames() {
        let (sim, modes) = hil(|_| {}, 3.0);
        assert!(modes.iter().any(|m| m.1 == Mode::Engaged));
        assert_eq!(sim.view.bad_checksums, 0);
        assert_eq!(sim.view.counter_errors, 0);
        assert_eq!(sim.view.drive_frames, 60);
        assert!(
            sim.speed > 5.5,
            "throttle 0.4 speeds the car up: {}",
            sim.speed
        );
    }

    #[test]
    fn a_lost_speed_message_brakes_on_the_first_tick_after_the_timeout() {
        let (sim, modes) = hil(
            |s| {
                s.inject(Fault {
                    kind: FaultKind::Drop(Message::Speed),
                    from_us: 1_000_001,
                    to_us: 10_000_000,
                });
                s.watch(1_000_000);
            },
            3.0,
        );
        let soft = modes
            .iter()
            .find(|m| m.1 == Mode::SoftDisable)
            .expect("soft disable");
        // Last speed frame at 1.000 s; timeout 100 ms; ticks every 50 ms.
        assert_eq!(soft.0, 1_150_000);
        assert!(soft.2.contains(Faults::SPEED_STALE));
        assert_eq!(sim.view.first_brake_after_us, Some(1_150_000));
        assert_eq!(sim.view.throttle_while_disengaged, 0);
        assert_eq!(sim.view.throttle_after_brake, 0);
        assert!(
            sim.view.drive_frames > 50,
            "commands went on after the brake"
        );
        assert!(
            modes
                .iter()
                .filter(|m| m.0 > soft.0)
                .all(|m| m.1 != Mode::Engaged),
            "never re-engages by itself"
        );
    }

    /// A drive command frame with these values, as a runtime would send it.
    fn drive_frame(db: &Database, map: &VehicleMapping, d: [f64; 4], counter: u8) -> CanFrame {
        let msg = &db.messages()[map.drive_message()];
        let mut data = vec![0u8; usize::from(msg.dlc)];
        for (b, v) in map.drive.iter().zip(d) {
            b.write(db, &mut data, v).unwrap();
        }
        e2e::protect(msg, &mut data, counter);
        CanFrame::new(msg.id, msg.extended, &data).unwrap()
    }

    #[test]
    fn a_navigation_change_shows_as_the_new_branchs_steer() {
        // The change at 1.000 s: the NAV frame goes out at 1.000 s (every
        // 100 ms from 0), the tick at 1.000 s runs the left branch, its
        // command goes out on that tick.
        let (sim, _) = hil_with(
            by_branch,
            |s| {
                s.change_nav(1_000_000, 3);
                s.watch(1_000_000);
            },
            2.0,
        );
        assert_eq!(sim.view.engaged_before_watch, Some(true));
        assert_eq!(sim.view.steer_before_watch, Some(0.0));
        let at = sim
            .view
            .first_steer_change_after_us
            .expect("the steer changed");
        assert!((1_000_000..=1_100_000).contains(&at), "{at}");
    }

    #[test]
    fn throttle_after_the_first_brake_is_counted() {
        let (db, map) = interface();
        let mut sim = VehicleSim::new(db.clone(), map.clone(), 5.0);
        sim.watch(50_000);
        let frames = [
            [0.0, 0.4, 0.0, 1.0], // before the watch: throttle is fine
            [0.0, 0.4, 0.0, 1.0], // after the watch, still throttling
            [0.0, 0.0, 0.3, 1.0], // the first brake
            [0.0, 0.2, 0.0, 1.0], // throttle again: a defect
            [0.0, 0.0, 0.3, 1.0],
        ];
        for (i, d) in frames.into_iter().enumerate() {
            let f = drive_frame(&db, &map, d, i as u8);
            sim.on_frame(&f, 50_000 * i as u64);
        }
        assert_eq!(sim.view.drive_frames, 5);
        assert_eq!(sim.view.counter_errors, 0);
        assert_eq!(sim.view.first_brake_after_us, Some(100_000));
        assert_eq!(sim.view.throttle_after_brake, 1);
        assert_eq!(sim.view.engaged_before_watch, Some(true));
    }

    #[test]
    fn corrupted_checksums_frozen_counters_and_floods_are_rejected() {
        for kind in [
            FaultKind::CorruptChecksum(Message::Nav),
            FaultKind::FreezeCounter(Message::Overrides),
            FaultKind::Flood { per_ms: 5 },
        ] {
            let (_, modes) = hil(
                |s| {
                    s.inject(Fault {
                        kind,
                        from_us: 1_000_000,
                        to_us: 1_500_000,
                    })
                },
                2.0,
            );
            let soft = modes.iter().find(|m| m.1 == Mode::SoftDisable);
            assert!(
                soft.is_some_and(|m| m.2.contains(Faults::RX_REJECTED)),
                "{kind:?}: {soft:?}"
            );
        }
    }

    #[test]
    fn a_silent_bus_at_start_never_engages() {
        let (sim, modes) = hil(
            |s| {
                s.inject(Fault {
                    kind: FaultKind::Silence,
                    from_us: 0,
                    to_us: u64::MAX,
                })
            },
            2.0,
        );
        assert!(modes.iter().all(|m| m.1 == Mode::Disengaged));
        assert_eq!(sim.view.throttle_while_disengaged, 0);
    }

    #[test]
    fn a_driver_override_disengages_on_the_same_tick() {
        let (sim, modes) = hil(
            |s| {
                s.inject(Fault {
                    kind: FaultKind::DriverOverride,
                    from_us: 1_000_000,
                    to_us: 1_200_000,
                });
                s.watch(1_000_000);
            },
            2.0,
        );
        let first = modes.iter().find(|m| m.0 >= 1_000_000).unwrap();
        assert_eq!(first.1, Mode::Disengaged, "{first:?}");
        // What the HIL harness checks: engaged before, and the disengaged
        // command on the bus from the tick that saw the override.
        assert_eq!(sim.view.engaged_before_watch, Some(true));
        assert_eq!(sim.view.first_brake_after_us, Some(1_000_000));
    }
}
