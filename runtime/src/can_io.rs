//! The CAN RX and TX paths of the control loop, independent of the backend
//! (file log, SocketCAN): received frames become the latest value per
//! signal with its receive time; guarded commands become frames.
//!
//! Owns [`RxStore`] (checks every received frame: known ID, DLC, checksum,
//! counter; counts each rejection by reason; keeps the newest accepted value
//! of speed, overrides and navigation command with its timestamp) and
//! [`TxEncoder`] (encodes only a [`SafeCommand`], fills counter and
//! checksum). Built at start; per frame nothing allocates, reads a clock
//! (times are passed in) or panics.

use statedrive_can::database::Database;
use statedrive_can::e2e::{self, CounterCheck, CounterStep, Reject, RejectCounts};
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::{Binding, VehicleMapping};

use crate::guard::{Faults, Mode, SafeCommand};

/// A value and when it was received (µs on the loop's clock).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped<T> {
    /// The value.
    pub value: T,
    /// Receive time, µs.
    pub at_us: u64,
}

/// Driver overrides.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Overrides {
    /// Brake pedal pressed.
    pub brake: bool,
    /// Accelerator pressed.
    pub accel: bool,
    /// Steering override.
    pub steer: bool,
}

impl Overrides {
    /// Any of them.
    pub fn any(&self) -> bool {
        self.brake || self.accel || self.steer
    }
}

/// The latest accepted vehicle inputs, checked frame by frame.
#[derive(Debug, Clone)]
pub struct RxStore {
    db: Database,
    map: VehicleMapping,
    /// Per message of the DBC: whether the runtime reads it.
    is_rx: Vec<bool>,
    /// Per message of the DBC: the counter check (for mapped RX messages).
    counters: Vec<Option<CounterCheck>>,
    /// Latest speed, m/s.
    pub speed: Option<Stamped<f32>>,
    /// Latest overrides.
    pub overrides: Option<Stamped<Overrides>>,
    /// Latest navigation command as a CARLA code (2–5), or `None` inside for
    /// a value the mapping does not know.
    pub nav: Option<Stamped<Option<u8>>>,
    /// Rejected frames by reason, since start.
    pub rejects: RejectCounts,
    /// Frames accepted, since start.
    pub accepted: u64,
}

fn read_bool(b: &Binding, db: &Database, data: &[u8]) -> Option<bool> {
    b.read(db, data).ok().flatten().map(|v| v >= 0.5)
}

impl RxStore {
    /// A store for the mapped RX messages of `db`.
    pub fn new(db: Database, map: VehicleMapping) -> RxStore {
        let mut counters = vec![None; db.messages().len()];
        let mut is_rx = vec![false; db.messages().len()];
        for i in map.rx_messages() {
            is_rx[i] = true;
            let m = &db.messages()[i];
            if let Some(c) = m.counter {
                counters[i] = Some(CounterCheck::new(m.signals[c].size, 1));
            }
        }
        RxStore {
            db,
            map,
            is_rx,
            counters,
            speed: None,
            overrides: None,
            nav: None,
            rejects: RejectCounts::default(),
            accepted: 0,
        }
    }

    /// The DBC.
    pub fn database(&self) -> &Database {
        &self.db
    }

    /// The mapping.
    pub fn mapping(&self) -> &VehicleMapping {
        &self.map
    }

    /// Check one received frame (ID, DLC, checksum, counter); count it as
    /// accepted or rejected by reason; when accepted, update the latest values.
    pub fn handle(&mut self, frame: &CanFrame, at_us: u64) -> Result<(), Reject> {
        match self.check(frame) {
            Ok(mi) => {
                self.accepted += 1;
                self.apply(mi, frame, at_us);
                Ok(())
            }
            Err(reason) => {
                self.rejects.add(reason);
                Err(reason)
            }
        }
    }

    /// The frame's message index, if the frame passes every check.
    fn check(&mut self, frame: &CanFrame) -> Result<usize, Reject> {
        let Some((mi, m)) = self.db.by_id(frame.id, frame.extended) else {
            return Err(Reject::UnknownId);
        };
        if !self.is_rx[mi] {
            return Err(Reject::UnknownId);
        }
        let data = frame.payload();
        if data.len() != usize::from(m.dlc) {
            return Err(Reject::WrongDlc);
        }
        if e2e::checksum_ok(m, data) == Some(false) {
            return Err(Reject::BadChecksum);
        }
        if let (Some(value), Some(check)) = (e2e::counter(m, data), self.counters[mi].as_mut()) {
            match check.check(value) {
                CounterStep::Accepted { lost } => self.rejects.lost += u64::from(lost),
                CounterStep::Rejected(reason) => return Err(reason),
            }
        }
        Ok(mi)
    }

    /// Take the values of an accepted frame of message `mi`.
    fn apply(&mut self, mi: usize, frame: &CanFrame, at_us: u64) {
        let data = frame.payload();
        let map = &self.map;
        if map.speed.message == mi
            && let Ok(Some(v)) = map.speed.read(&self.db, data)
        {
            self.speed = Some(Stamped {
                value: v as f32,
                at_us,
            });
        }
        if map.nav_command.message == mi
            && let Ok(Some(v)) = map.nav_command.read(&self.db, data)
        {
            let raw = ((v - map.nav_command.offset) / map.nav_command.scale).round() as i64;
            self.nav = Some(Stamped {
                value: map.nav_code(raw),
                at_us,
            });
        }
        let ov = [map.brake_pedal, map.accel_pedal, map.steer_override];
        if ov.iter().any(|b| b.message == mi) {
            let mut o = self.overrides.map_or(Overrides::default(), |s| s.value);
            if map.brake_pedal.message == mi {
                o.brake = read_bool(&map.brake_pedal, &self.db, data).unwrap_or(o.brake);
            }
            if map.accel_pedal.message == mi {
                o.accel = read_bool(&map.accel_pedal, &self.db, data).unwrap_or(o.accel);
            }
            if map.steer_override.message == mi {
                o.steer = read_bool(&map.steer_override, &self.db, data).unwrap_or(o.steer);
            }
            self.overrides = Some(Stamped { value: o, at_us });
        }
    }

    /// Timeout (µs) of a message: `stale_periods` cycle times, or an override.
    pub fn timeout_us(&self, message: usize, override_ms: u32, stale_periods: u32) -> u64 {
        if override_ms > 0 {
            return u64::from(override_ms) * 1000;
        }
        let cycle = self.db.messages()[message].cycle_time_ms.unwrap_or(100);
        u64::from(cycle) * 1000 * u64::from(stale_periods)
    }

    /// Forget counter history of a message (after it timed out).
    pub fn resync(&mut self, message: usize) {
        if let Some(c) = self.counters.get_mut(message).and_then(Option::as_mut) {
            c.reset();
        }
    }
}

/// What the status heartbeat reports.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Status {
    /// Guard state.
    pub mode_code: u8,
    /// Active faults.
    pub faults: Faults,
    /// Last tick's latency, ms.
    pub tick_latency_ms: f32,
    /// Deadline misses since start.
    pub deadline_misses: u32,
}

impl Status {
    /// A status for this mode and these faults.
    pub fn new(mode: Mode, faults: Faults, tick_latency_ms: f32, deadline_misses: u32) -> Status {
        Status {
            mode_code: mode.code(),
            faults,
            tick_latency_ms,
            deadline_misses,
        }
    }
}

/// Encodes the drive command and the status heartbeat.
#[derive(Debug, Clone)]
pub struct TxEncoder {
    drive_counter: u8,
    status_counter: u8,
}

impl Default for TxEncoder {
    fn default() -> Self {
        TxEncoder::new()
    }
}

fn encode(db: &Database, bindings: &[Binding], values: &[f64], counter: u8) -> Option<CanFrame> {
    let mi = bindings.first()?.message;
    let m = &db.messages()[mi];
    let mut data = [0u8; 8];
    let payload = &mut data[..usize::from(m.dlc)];
    for (b, &v) in bindings.iter().zip(values) {
        // Clamping is reported by the codec; the guard already keeps the
        // values inside the limits, so it never triggers for commands.
        let _ = b.write(db, payload, v);
    }
    e2e::protect(m, payload, counter);
    CanFrame::new(m.id, m.extended, payload)
}

impl TxEncoder {
    /// Counters start at 0.
    pub fn new() -> TxEncoder {
        TxEncoder {
            drive_counter: 0,
            status_counter: 0,
        }
    }

    /// The drive command frame. Only a guard-made [`SafeCommand`] is accepted.
    pub fn drive(
        &mut self,
        db: &Database,
        map: &VehicleMapping,
        cmd: &SafeCommand,
    ) -> Option<CanFrame> {
        let s = cmd.stop();
        let b = |v: bool| if v { 1.0 } else { 0.0 };
        let values = [
            f64::from(cmd.steer()),
            f64::from(cmd.throttle()),
            f64::from(cmd.brake()),
            b(cmd.engaged()),
            b(s[0]),
            b(s[1]),
            b(s[2]),
        ];
        let f = encode(db, &map.drive, &values, self.drive_counter);
        self.drive_counter = self.drive_counter.wrapping_add(1);
        f
    }

    /// The status heartbeat frame.
    pub fn status(&mut self, db: &Database, map: &VehicleMapping, st: &Status) -> Option<CanFrame> {
        let values = [
            f64::from(st.mode_code),
            f64::from(st.faults.0),
            f64::from(st.tick_latency_ms),
            f64::from(st.deadline_misses),
        ];
        let f = encode(db, &map.status, &values, self.status_counter);
        self.status_counter = self.status_counter.wrapping_add(1);
        f
    }
}
