//! The CAN RX and TX paths, independent of the backend (file log,
//! SocketCAN): received frames become the control core's
//! [`VehicleInputs`]; guarded commands become frames.
//!
//! Owns [`RxStore`], whose RX-check table (in the spirit of panda's) has one
//! declared row per message the runtime reads ([`RxCheck`]: ID, DLC,
//! checksum, counter, timeout), checks every received frame against its row,
//! counts each rejection by reason and keeps the newest accepted value of
//! speed, each override signal and the navigation command with its receive
//! time; and [`TxEncoder`] (encodes only a [`SafeCommand`], fills counter
//! and checksum). Timeouts are resolved here, once, from the DBC's cycle
//! times and the config ([`InputTimeouts`]). A message silent for longer
//! than its timeout resynchronises its counter on the next frame (the
//! first frame after a gap is not a counter jump). A frame whose speed is
//! beyond [`SPEED_LIMIT`] (or no f32 can hold it) is rejected like one with
//! a bad checksum (`out_of_range`), never read as another speed. Built at
//! start; per frame
//! nothing allocates, reads a clock (times are passed in) or panics.

use statedrive_can::database::Database;
use statedrive_can::e2e::{self, CounterCheck, CounterStep, Protection, Reject, RejectCounts};
use statedrive_can::frame::CanFrame;
use statedrive_can::layout::{Clamp, MAX_PAYLOAD};
use statedrive_can::mapping::{Binding, EngageMode, VehicleMapping};

use crate::control::config::Timeouts;
use crate::control::guard::{Faults, Mode, SafeCommand};
use crate::control::{InputTimeouts, Stamped, VehicleInputs};

/// The largest speed (either direction, m/s) a frame may report: beyond it
/// the frame is rejected (`out_of_range`), like one with a bad checksum.
pub const SPEED_LIMIT: f32 = 100.0;

/// One row of the RX-check table: a message the runtime reads and how each
/// of its frames is checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RxCheck {
    /// Index of the message in the DBC.
    pub message: usize,
    /// CAN ID.
    pub id: u32,
    /// 29-bit ID.
    pub extended: bool,
    /// Payload length every frame must have.
    pub dlc: u8,
    /// Its end-to-end protection (the mapping's choice): the checksum,
    /// when it has one, is checked on every frame.
    pub protection: Protection,
    /// The counter check, when the protection has a counter.
    pub counter: Option<CounterCheck>,
    /// Stale after this long without an accepted frame, µs: the shortest
    /// timeout of the inputs it carries. The first frame after that
    /// resynchronises the counter.
    pub timeout_us: u64,
    /// Receive time of the last accepted frame, µs.
    pub last_us: Option<u64>,
    /// Frames accepted.
    pub accepted: u64,
    /// Counter resynchronisations after a timeout.
    pub resyncs: u64,
}

/// The latest accepted vehicle inputs, checked frame by frame.
#[derive(Debug, Clone)]
pub struct RxStore {
    db: Database,
    map: VehicleMapping,
    table: Vec<RxCheck>,
    timeouts: InputTimeouts,
    inputs: VehicleInputs,
    /// Engage and disengage requests seen since they were last taken.
    requests: Requests,
    /// Rejected frames by reason, since start.
    pub rejects: RejectCounts,
    /// Frames accepted, since start.
    pub accepted: u64,
}

/// Timeout (µs) of an input carried by `message`: the config's override when
/// set (> 0), else `stale_periods` cycle times of the message.
fn input_timeout(db: &Database, message: usize, override_ms: u32, stale_periods: u32) -> u64 {
    if override_ms > 0 {
        return u64::from(override_ms) * 1000;
    }
    db.messages()[message].period_us() * u64::from(stale_periods)
}

/// The longest input timeout the guard works with, ms: beyond it a frozen
/// input would drive on its last value for too long.
pub const MAX_INPUT_TIMEOUT_MS: u64 = 10_000;

/// The longest cycle time of a message the runtime sends, ms: the drive
/// command's period is also the stale camera's re-tick period and the
/// soft-disable ramp's step.
pub const MAX_TX_PERIOD_MS: u64 = 1_000;

/// A DBC, mapping and config that together give the guard unusable times.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum InterfaceError {
    /// An input's timeout, as resolved, is too long.
    #[error(
        "{input}: a timeout of {ms} ms ({how}) is more than the {MAX_INPUT_TIMEOUT_MS} ms the guard allows"
    )]
    Timeout {
        /// `speed`, `nav_command`, `brake_pedal`, ...
        input: &'static str,
        /// The resolved timeout.
        ms: u64,
        /// Where it comes from.
        how: String,
    },
    /// A message the runtime sends cycles too slowly.
    #[error(
        "message {message}: a cycle time of {ms} ms is more than the {MAX_TX_PERIOD_MS} ms allowed for a message the runtime sends"
    )]
    TxPeriod {
        /// The message.
        message: String,
        /// Its cycle time.
        ms: u64,
    },
}

/// Check, before the loop, that the timeouts the DBC's cycle times and the
/// config resolve to are usable: each input's at most
/// [`MAX_INPUT_TIMEOUT_MS`], the drive command's and the status's cycle at
/// most [`MAX_TX_PERIOD_MS`].
pub fn check_interface(
    db: &Database,
    map: &VehicleMapping,
    cfg: &Timeouts,
) -> Result<(), InterfaceError> {
    for mi in [map.drive_message(), map.status_message()] {
        let m = &db.messages()[mi];
        let ms = m.period_us() / 1000;
        if ms > MAX_TX_PERIOD_MS {
            return Err(InterfaceError::TxPeriod {
                message: m.name.clone(),
                ms,
            });
        }
    }
    let overrides = map.overrides();
    let inputs = [
        (
            "speed",
            map.speed.message,
            cfg.speed_ms,
            "timeouts.speed_ms",
        ),
        (
            "nav_command",
            map.nav_command.message,
            cfg.nav_ms,
            "timeouts.nav_ms",
        ),
        (
            "brake_pedal",
            overrides[0].message,
            cfg.overrides_ms,
            "timeouts.overrides_ms",
        ),
        (
            "accel_pedal",
            overrides[1].message,
            cfg.overrides_ms,
            "timeouts.overrides_ms",
        ),
        (
            "steer_override",
            overrides[2].message,
            cfg.overrides_ms,
            "timeouts.overrides_ms",
        ),
    ];
    // The engage inputs are timed like the overrides (`RxStore::new`): a
    // stale disengage button is as unsafe as a stale brake pedal.
    let controls = [
        ("engage", map.engage.engage.map(|(b, _)| b.message)),
        ("disengage", map.engage.disengage.map(|b| b.message)),
    ]
    .into_iter()
    .filter_map(|(input, m)| Some((input, m?, cfg.overrides_ms, "timeouts.overrides_ms")));
    for (input, message, override_ms, key) in inputs.into_iter().chain(controls) {
        let ms = input_timeout(db, message, override_ms, cfg.stale_periods) / 1000;
        if ms > MAX_INPUT_TIMEOUT_MS {
            let m = &db.messages()[message];
            let how = if override_ms > 0 {
                key.to_string()
            } else {
                format!(
                    "timeouts.stale_periods {} x the {} ms cycle time of {}",
                    cfg.stale_periods,
                    m.period_us() / 1000,
                    m.name
                )
            };
            return Err(InterfaceError::Timeout { input, ms, how });
        }
    }
    Ok(())
}

/// Engage and disengage requests: the edges of the mapping's engage inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Requests {
    /// The engage input rose (a press, or cruise control switching on).
    pub engage: bool,
    /// The disengage button was pressed, or a level engage input fell.
    pub disengage: bool,
}

fn read_bool(b: &Binding, db: &Database, data: &[u8]) -> Option<bool> {
    b.read(db, data).ok().flatten().map(|v| v >= 0.5)
}

impl RxStore {
    /// A store for the mapped RX messages of `db`, with the timeouts of
    /// `cfg` (0 = from the DBC's cycle times).
    pub fn new(db: Database, map: VehicleMapping, cfg: &Timeouts) -> RxStore {
        let overrides = map.overrides();
        let timeouts = InputTimeouts {
            speed_us: input_timeout(&db, map.speed.message, cfg.speed_ms, cfg.stale_periods),
            nav_us: input_timeout(&db, map.nav_command.message, cfg.nav_ms, cfg.stale_periods),
            overrides_us: overrides
                .map(|b| input_timeout(&db, b.message, cfg.overrides_ms, cfg.stale_periods)),
            controls_us: [map.engage.engage.map(|(b, _)| b), map.engage.disengage].map(|b| {
                b.map(|b| input_timeout(&db, b.message, cfg.overrides_ms, cfg.stale_periods))
            }),
            camera_us: u64::from(cfg.camera_ms) * 1000,
            deadline_us: u64::from(cfg.deadline_ms) * 1000,
        };
        // Every input with its timeout; a message's row takes the shortest of
        // the inputs it carries.
        let inputs = [
            (map.speed, timeouts.speed_us),
            (map.nav_command, timeouts.nav_us),
        ]
        .into_iter()
        .chain(overrides.into_iter().zip(timeouts.overrides_us))
        .chain(
            [map.engage.engage.map(|(b, _)| b), map.engage.disengage]
                .into_iter()
                .zip(timeouts.controls_us)
                .filter_map(|(b, us)| Some((b?, us?))),
        );
        let carried = |mi: usize| {
            inputs
                .clone()
                .filter(|(b, _)| b.message == mi)
                .map(|(_, us)| us)
                .min()
                .unwrap_or(u64::MAX)
        };
        let table = map
            .rx_messages()
            .into_iter()
            .map(|mi| {
                let m = &db.messages()[mi];
                let protection = *map.protection(mi);
                RxCheck {
                    message: mi,
                    id: m.id,
                    extended: m.extended,
                    dlc: m.dlc,
                    protection,
                    counter: e2e::counter_check(m, &protection),
                    timeout_us: carried(mi),
                    last_us: None,
                    accepted: 0,
                    resyncs: 0,
                }
            })
            .collect();
        RxStore {
            db,
            map,
            table,
            timeouts,
            inputs: VehicleInputs::default(),
            requests: Requests::default(),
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

    /// The RX-check table, one row per message read.
    pub fn table(&self) -> &[RxCheck] {
        &self.table
    }

    /// Every input's timeout, resolved at construction.
    pub fn timeouts(&self) -> InputTimeouts {
        self.timeouts
    }

    /// The newest accepted inputs with their receive times.
    pub fn inputs(&self) -> &VehicleInputs {
        &self.inputs
    }

    /// The engage and disengage requests seen since the last call (each
    /// edge once).
    pub fn take_requests(&mut self) -> Requests {
        core::mem::take(&mut self.requests)
    }

    /// Check one received frame against its row (ID, DLC, checksum, counter,
    /// resynchronising the counter after a timeout); count it as accepted or
    /// rejected by reason; when accepted, update the inputs it carries.
    pub fn handle(&mut self, frame: &CanFrame, at_us: u64) -> Result<(), Reject> {
        match self
            .check(frame, at_us)
            .and_then(|row| self.plausible(row, frame))
        {
            Ok(row) => {
                self.accepted += 1;
                let r = &mut self.table[row];
                r.accepted += 1;
                r.last_us = Some(at_us);
                let message = r.message;
                self.apply(message, frame, at_us);
                Ok(())
            }
            Err(reason) => {
                self.rejects.add(reason);
                self.inputs.rejected = self.rejects.total();
                Err(reason)
            }
        }
    }

    /// The row again if the values the frame carries are plausible: a speed
    /// within [`SPEED_LIMIT`] (a double signal can hold one no f32 can,
    /// which would reach the guard as infinity and be read as 0 m/s).
    fn plausible(&self, row: usize, frame: &CanFrame) -> Result<usize, Reject> {
        let (db, map) = (&self.db, &self.map);
        if map.speed.message == self.table[row].message
            && let Ok(Some(v)) = map.speed.read(db, frame.payload())
            && (v.is_nan() || v.abs() > f64::from(SPEED_LIMIT))
        {
            return Err(Reject::OutOfRange);
        }
        Ok(row)
    }

    /// The frame's row, if the frame passes every check.
    fn check(&mut self, frame: &CanFrame, at_us: u64) -> Result<usize, Reject> {
        let row = self
            .table
            .iter()
            .position(|r| r.id == frame.id && r.extended == frame.extended)
            .ok_or(Reject::UnknownId)?;
        let r = &mut self.table[row];
        let data = frame.payload();
        let m = &self.db.messages()[r.message];
        // A classic frame of an FD message (or the reverse) is as wrong as
        // one of another length.
        if data.len() != usize::from(r.dlc) || frame.fd != m.fd {
            return Err(Reject::WrongDlc);
        }
        let p = &r.protection;
        if p.checksum.is_some() && e2e::checksum_ok(m, p, data) != Some(true) {
            return Err(Reject::BadChecksum);
        }
        if let (Some(value), Some(check)) = (e2e::counter(m, p, data), r.counter.as_mut()) {
            if r.last_us
                .is_some_and(|last| at_us.saturating_sub(last) > r.timeout_us)
            {
                // Timed out: the sender may have restarted its counter.
                check.reset();
                r.resyncs += 1;
            }
            match check.check(value) {
                CounterStep::Accepted { lost } => self.rejects.lost += u64::from(lost),
                CounterStep::Rejected(reason) => return Err(reason),
            }
        }
        Ok(row)
    }

    /// Take the values of an accepted frame of message `mi`.
    fn apply(&mut self, mi: usize, frame: &CanFrame, at_us: u64) {
        let data = frame.payload();
        let (db, map) = (&self.db, &self.map);
        if map.speed.message == mi
            && let Ok(Some(v)) = map.speed.read(db, data)
        {
            self.inputs.speed = Some(Stamped {
                value: v as f32,
                at_us,
            });
        }
        if map.nav_command.message == mi
            && let Ok(Some(v)) = map.nav_command.read(db, data)
        {
            let raw = ((v - map.nav_command.offset) / map.nav_command.scale).round() as i64;
            self.inputs.nav = Some(Stamped {
                value: map.nav_code(raw),
                at_us,
            });
        }
        for (slot, b) in self.inputs.overrides.iter_mut().zip(map.overrides()) {
            if b.message == mi
                && let Some(value) = read_bool(&b, db, data)
            {
                *slot = Some(Stamped { value, at_us });
            }
        }
        // The engage inputs ask on their edges (never on the first value
        // read: a cruise control already on at start does not engage).
        let controls = [
            map.engage.engage.map(|(b, m)| (b, Some(m))),
            map.engage.disengage.map(|b| (b, None)),
        ];
        for (slot, control) in self.inputs.controls.iter_mut().zip(controls) {
            let Some((b, mode)) = control else {
                continue;
            };
            if b.message != mi {
                continue;
            }
            let Some(value) = read_bool(&b, db, data) else {
                continue;
            };
            let was = slot.map(|s| s.value);
            let rose = was == Some(false) && value;
            let fell = was == Some(true) && !value;
            match mode {
                Some(EngageMode::Button) => self.requests.engage |= rose,
                Some(EngageMode::Level) => {
                    self.requests.engage |= rose;
                    self.requests.disengage |= fell;
                }
                None => self.requests.disengage |= rose,
            }
            *slot = Some(Stamped { value, at_us });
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
    /// Frames sent with a value clamped to its signal's range.
    pub clamped: u64,
}

impl Default for TxEncoder {
    fn default() -> Self {
        TxEncoder::new()
    }
}

/// One frame of `bindings`' message with `values`, and whether a value was
/// clamped to its signal's range; `None` when a value cannot be written
/// (the frame is not sent, rather than sent with that signal at 0).
fn encode(
    db: &Database,
    protection: &Protection,
    bindings: &[Binding],
    values: &[f64],
    counter: u8,
) -> Option<(CanFrame, bool)> {
    let mi = bindings.first()?.message;
    let m = &db.messages()[mi];
    let mut data = [0u8; MAX_PAYLOAD];
    let payload = &mut data[..usize::from(m.dlc)];
    let mut clamped = false;
    for (b, &v) in bindings.iter().zip(values) {
        // The guard keeps commands inside the limits, so only telemetry
        // (a tick latency beyond its signal) clamps in practice.
        clamped |= b.write(db, payload, v).ok()? != Clamp::None;
    }
    e2e::protect(m, protection, payload, counter);
    CanFrame::for_message(m, payload).map(|f| (f, clamped))
}

impl TxEncoder {
    /// Counters start at 0.
    pub fn new() -> TxEncoder {
        TxEncoder {
            drive_counter: 0,
            status_counter: 0,
            clamped: 0,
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
        let p = map.protection(map.drive_message());
        let f = encode(db, p, &map.drive, &values, self.drive_counter);
        self.drive_counter = self.drive_counter.wrapping_add(p.counter_step);
        self.count(f)
    }

    /// The status heartbeat frame.
    pub fn status(&mut self, db: &Database, map: &VehicleMapping, st: &Status) -> Option<CanFrame> {
        let values = [
            f64::from(st.mode_code),
            f64::from(st.faults.0),
            f64::from(st.tick_latency_ms),
            f64::from(st.deadline_misses),
        ];
        let p = map.protection(map.status_message());
        let f = encode(db, p, &map.status, &values, self.status_counter);
        self.status_counter = self.status_counter.wrapping_add(p.counter_step);
        self.count(f)
    }

    fn count(&mut self, f: Option<(CanFrame, bool)>) -> Option<CanFrame> {
        let (frame, clamped) = f?;
        self.clamped += u64::from(clamped);
        Some(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use statedrive_can::vehicle::{VehicleSender, VehicleSignals};

    fn store() -> RxStore {
        let db = Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
        let map = VehicleMapping::parse(statedrive_can::STATEDRIVE_MAPPING, &db).unwrap();
        RxStore::new(db, map, &Timeouts::default())
    }

    fn speed_frame(rx: &RxStore, counter: u8) -> CanFrame {
        let vehicle = VehicleSender::new(rx.database().clone(), rx.mapping().clone());
        let signals = VehicleSignals {
            speed: 5.0,
            ..VehicleSignals::default()
        };
        vehicle
            .encode(rx.mapping().speed.message, &signals, counter, false)
            .unwrap()
    }

    #[test]
    fn timeouts_from_slow_cycle_times_are_refused_before_the_loop() {
        let db = Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
        let map = VehicleMapping::parse(statedrive_can::STATEDRIVE_MAPPING, &db).unwrap();
        assert_eq!(check_interface(&db, &map, &Timeouts::default()), Ok(()));
        let slow = statedrive_can::STATEDRIVE_DBC.replace(
            "BA_ \"GenMsgCycleTime\" BO_ 416 10;",
            "BA_ \"GenMsgCycleTime\" BO_ 416 10000;",
        );
        assert_ne!(slow, statedrive_can::STATEDRIVE_DBC);
        let db = Database::parse(&slow).unwrap();
        let e = check_interface(&db, &map, &Timeouts::default()).unwrap_err();
        assert!(
            e.to_string().starts_with(
                "speed: a timeout of 100000 ms (timeouts.stale_periods 10 x the 10000 ms cycle time of VEHICLE_SPEED)"
            ),
            "{e}"
        );
        // An explicit, shorter timeout makes it usable again.
        let cfg = Timeouts {
            speed_ms: 500,
            ..Timeouts::default()
        };
        assert_eq!(check_interface(&db, &map, &cfg), Ok(()));
        let slow_tx = statedrive_can::STATEDRIVE_DBC.replace(
            "BA_ \"GenMsgCycleTime\" BO_ 512 50;",
            "BA_ \"GenMsgCycleTime\" BO_ 512 5000;",
        );
        assert_ne!(slow_tx, statedrive_can::STATEDRIVE_DBC);
        let db = Database::parse(&slow_tx).unwrap();
        assert!(matches!(
            check_interface(&db, &map, &Timeouts::default()),
            Err(InterfaceError::TxPeriod { ms: 5000, .. })
        ));
    }

    #[test]
    fn the_engage_inputs_ask_on_their_edges_never_on_the_first_value() {
        let mut rx = store();
        let vehicle = VehicleSender::new(rx.database().clone(), rx.mapping().clone());
        let m = rx.mapping().overrides()[0].message;
        let send = |rx: &mut RxStore, counter: u8, engage: bool, disengage: bool| {
            let s = VehicleSignals {
                engage,
                disengage,
                ..VehicleSignals::default()
            };
            let f = vehicle.encode(m, &s, counter, false).unwrap();
            rx.handle(&f, u64::from(counter) * 20_000).unwrap();
            rx.take_requests()
        };
        let none = Requests::default();
        let engage = Requests {
            engage: true,
            disengage: false,
        };
        let cancel = Requests {
            engage: false,
            disengage: true,
        };
        // Held from the first frame: no request (a button stuck at start).
        assert_eq!(send(&mut rx, 0, true, false), none);
        assert_eq!(send(&mut rx, 1, false, false), none);
        assert_eq!(send(&mut rx, 2, true, false), engage);
        assert_eq!(send(&mut rx, 3, true, false), none); // held: once
        assert_eq!(send(&mut rx, 4, false, true), cancel);
        assert_eq!(send(&mut rx, 5, false, true), none);
        assert_eq!(send(&mut rx, 6, false, false), none);
        // The message carries the overrides too: its timeout is theirs.
        let t = rx.timeouts();
        assert_eq!(t.controls_us, [Some(t.overrides_us[0]); 2]);
        // A "level" input (cruise control): rising engages, falling disengages.
        let db = Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
        let text =
            statedrive_can::STATEDRIVE_MAPPING.replace("mode = \"button\"", "mode = \"level\"");
        let map = VehicleMapping::parse(&text, &db).unwrap();
        let mut rx = RxStore::new(db, map, &Timeouts::default());
        assert_eq!(send(&mut rx, 0, false, false), none);
        assert_eq!(send(&mut rx, 1, true, false), engage);
        assert_eq!(send(&mut rx, 2, true, false), none);
        assert_eq!(send(&mut rx, 3, false, false), cancel);
    }

    /// The shipped real-vehicle interfaces: (DBC, mapping).
    const VEHICLES: [(&str, &str); 2] = [
        (
            include_str!("../../../can-dbc/vehicles/toyota_nodsu_pt.dbc"),
            include_str!("../../../can-dbc/mappings/toyota_nodsu.toml"),
        ),
        (
            include_str!("../../../can-dbc/vehicles/vw_mqb.dbc"),
            include_str!("../../../can-dbc/mappings/vw_mqb.toml"),
        ),
    ];

    #[test]
    fn the_shipped_vehicles_frames_pass_the_rx_checks_and_engage_on_their_edges() {
        for (dbc, mapping) in VEHICLES {
            let db = Database::parse(dbc).unwrap();
            let map = VehicleMapping::parse(mapping, &db).unwrap();
            assert_eq!(check_interface(&db, &map, &Timeouts::default()), Ok(()));
            let vehicle = VehicleSender::new(db.clone(), map.clone());
            let mut rx = RxStore::new(db.clone(), map.clone(), &Timeouts::default());
            let rows: Vec<usize> = rx.table().iter().map(|r| r.message).collect();
            let mut asked = Requests::default();
            for step in 0..40u8 {
                // Speed 12.5 m/s; the engage input on from frame 10 (a level
                // rises, a button is pressed) and off from frame 20; the
                // cancel button pressed from frame 30.
                let signals = VehicleSignals {
                    speed: 12.5,
                    engage: (10..20).contains(&step),
                    disengage: step >= 30,
                    ..VehicleSignals::default()
                };
                for &mi in &rows {
                    let f = vehicle.encode(mi, &signals, step, false).unwrap();
                    let at = u64::from(step) * 10_000;
                    assert_eq!(
                        rx.handle(&f, at),
                        Ok(()),
                        "{} frame {step}",
                        db.messages()[mi].name
                    );
                    let r = rx.take_requests();
                    asked.engage |= r.engage;
                    asked.disengage |= r.disengage;
                    if step == 10 && r.engage {
                        assert!(!r.disengage);
                    }
                }
                // A corrupted checksum is refused under each message's scheme.
                for &mi in &rows {
                    if map.protection(mi).checksum.is_some() {
                        let bad = vehicle.encode(mi, &signals, step, true).unwrap();
                        let at = u64::from(step) * 10_000 + 1;
                        assert_eq!(rx.handle(&bad, at), Err(Reject::BadChecksum));
                    }
                }
            }
            assert!(asked.engage && asked.disengage, "{asked:?}");
            let v = rx.inputs().speed.unwrap().value;
            assert!((v - 12.5).abs() < 0.01, "{v}");
            assert!(!rx.inputs().driver_override());
        }
    }

    #[test]
    fn an_implausible_speed_is_rejected_not_read() {
        let mut rx = store();
        let vehicle = VehicleSender::new(rx.database().clone(), rx.mapping().clone());
        let at = |speed: f64| VehicleSignals {
            speed,
            ..VehicleSignals::default()
        };
        let m = rx.mapping().speed.message;
        let ok = vehicle.encode(m, &at(99.0), 0, false).unwrap();
        assert_eq!(rx.handle(&ok, 1_000), Ok(()));
        // 150 m/s fits the DBC's 16-bit signal (to 655.35) but no vehicle.
        let far = vehicle.encode(m, &at(150.0), 1, false).unwrap();
        assert_eq!(rx.handle(&far, 2_000), Err(Reject::OutOfRange));
        assert_eq!(rx.inputs().speed.map(|s| s.value), Some(99.0));
        assert_eq!(rx.rejects.get(Reject::OutOfRange), 1);
    }

    #[test]
    fn the_table_has_one_row_per_message_read_with_its_checks_and_timeout() {
        let rx = store();
        let rows: Vec<(u32, u8, bool, bool, u64)> = rx
            .table()
            .iter()
            .map(|r| {
                (
                    r.id,
                    r.dlc,
                    r.protection.checksum.is_some(),
                    r.counter.is_some(),
                    r.timeout_us,
                )
            })
            .collect();
        // 10 cycle times each: 10 ms, 20 ms, 100 ms.
        assert_eq!(
            rows,
            [
                (0x1A0, 4, true, true, 100_000),
                (0x1A4, 4, true, true, 200_000),
                (0x1B0, 3, true, true, 1_000_000)
            ]
        );
        let t = rx.timeouts();
        assert_eq!(
            (t.speed_us, t.nav_us, t.overrides_us),
            (100_000, 1_000_000, [200_000; 3])
        );
        let cfg = Timeouts {
            speed_ms: 30,
            overrides_ms: 70,
            ..Timeouts::default()
        };
        let rx = RxStore::new(rx.database().clone(), rx.mapping().clone(), &cfg);
        assert_eq!(rx.timeouts().speed_us, 30_000);
        assert_eq!(rx.timeouts().overrides_us, [70_000; 3]);
        assert_eq!(rx.table()[0].timeout_us, 30_000);
    }

    #[test]
    fn a_message_silent_past_its_timeout_resynchronises_its_counter() {
        for (gap_us, expect) in [
            // Within the 100 ms timeout a jump is a jump.
            (50_000, Err(Reject::CounterJump)),
            // After it, the sender may have restarted: resynchronise.
            (150_000, Ok(())),
        ] {
            let mut rx = store();
            for (i, t) in [0u64, 10_000, 20_000].into_iter().enumerate() {
                let f = speed_frame(&rx, i as u8);
                rx.handle(&f, t).unwrap();
            }
            let f = speed_frame(&rx, 9);
            assert_eq!(rx.handle(&f, 20_000 + gap_us), expect, "gap {gap_us}");
            let row = rx.table()[0];
            assert_eq!(row.resyncs, u64::from(expect.is_ok()), "gap {gap_us}");
            if expect.is_ok() {
                assert_eq!(row.last_us, Some(20_000 + gap_us));
                assert_eq!(rx.inputs().speed.unwrap().at_us, 20_000 + gap_us);
                // The counter goes on from the new value.
                let f = speed_frame(&rx, 10);
                assert_eq!(rx.handle(&f, 30_000 + gap_us), Ok(()));
            } else {
                assert_eq!(rx.inputs().rejected, 1);
                assert_eq!(rx.inputs().speed.unwrap().at_us, 20_000);
            }
        }
    }

    #[test]
    fn unknown_ids_wrong_lengths_and_bad_checksums_are_rejected_by_reason() {
        let mut rx = store();
        let f = CanFrame::new(0x7FF, false, &[0; 8]).unwrap();
        assert_eq!(rx.handle(&f, 0), Err(Reject::UnknownId));
        // DRIVE_COMMAND is in the DBC but the runtime sends it: not read.
        let f = CanFrame::new(0x200, false, &[0; 8]).unwrap();
        assert_eq!(rx.handle(&f, 0), Err(Reject::UnknownId));
        let f = CanFrame::new(0x1A0, false, &[0; 5]).unwrap();
        assert_eq!(rx.handle(&f, 0), Err(Reject::WrongDlc));
        let mut f = speed_frame(&rx, 0);
        f.data[3] ^= 1;
        assert_eq!(rx.handle(&f, 0), Err(Reject::BadChecksum));
        assert_eq!(rx.rejects.get(Reject::UnknownId), 2);
        assert_eq!(rx.inputs().rejected, 4);
        assert_eq!(rx.accepted, 0);
        assert!(rx.inputs().speed.is_none());
    }
}
