//! The vehicle's side of the interface: the frames a vehicle sends the
//! runtime (speed, driver overrides, navigation command), each message at
//! its DBC cycle time with its counter and checksum, every value encoded
//! through the [`VehicleMapping`].
//!
//! Owns [`VehicleSender`], the one sender of vehicle frames: `statedrive
//! replay` (the recorded speed and command), the HIL simulator and the
//! tests all use it; and [`VehicleReceiver`], the one reader of the
//! runtime's frames on the vehicle's side (the drive command and the status
//! heartbeat, their checksums and counters checked), which the HIL
//! simulator and the closed-loop world bridge share. The schedule is per *message*, not per signal: a
//! message that carries several of the runtime's inputs (three override
//! bits in one `PEDALS` frame) goes out as one frame with all of them. Time
//! is passed in (µs); nothing here reads a clock, does I/O, allocates after
//! construction or panics.
//!
//! **Schedule**: every message is first due at 0, then every period on a
//! fixed grid. A sender polled late (a stalled process) sends each late
//! message once, not a burst of the missed ones, and goes on with the next
//! slot of its grid after that time.
//!
//! **Values**: a value outside what its signal carries (a speed of 1e39
//! m/s on a 16-bit signal, or beyond `f32::MAX` on a float one) is clamped
//! to the signal's range and the clamp reported ([`Encoded::clamped`],
//! [`SenderStats::clamped`]); a NaN or infinite value is refused
//! ([`VehicleError::NonFinite`]): that message's frame is not sent (its
//! counter does not move, as for a dropped frame) and the refusal is
//! counted ([`SenderStats::refused`]), never sent as some other value (an
//! unencodable speed used to go out as 0 m/s).

use crate::database::Database;
use crate::e2e;
use crate::frame::CanFrame;
use crate::layout::{Clamp, CodecError, MAX_PAYLOAD};
use crate::mapping::{Binding, VehicleMapping};

/// Why a vehicle frame was not encoded.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum VehicleError {
    /// The message index is outside the DBC.
    #[error("message index {0} is outside the DBC")]
    UnknownMessage(usize),
    /// A value is NaN or infinite: the frame is refused, not sent.
    #[error("{logical}: {value} is not a finite value; the frame is not sent")]
    NonFinite {
        /// The logical signal (`rx.speed`).
        logical: &'static str,
        /// The value given.
        value: f64,
    },
    /// The codec refused a value (a payload of the wrong length).
    #[error("{logical}: {source}")]
    Codec {
        /// The logical signal.
        logical: &'static str,
        /// What the codec said.
        source: CodecError,
    },
}

/// One encoded vehicle frame and the first value it had to clamp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Encoded {
    /// The frame.
    pub frame: CanFrame,
    /// The first logical signal clamped to its signal's range, and how.
    pub clamped: Option<(&'static str, Clamp)>,
}

/// What the sender did since it was made.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SenderStats {
    /// Frames sent.
    pub sent: u64,
    /// Frames sent with a value clamped to its signal's range.
    pub clamped: u64,
    /// Frames refused (a non-finite value): not sent.
    pub refused: u64,
    /// The latest refusal.
    pub last_error: Option<VehicleError>,
}

/// What the vehicle reports, in the runtime's units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSignals {
    /// Forward speed, m/s.
    pub speed: f64,
    /// Brake pedal pressed.
    pub brake_pedal: bool,
    /// Accelerator pressed.
    pub accel_pedal: bool,
    /// The driver steers.
    pub steer_override: bool,
    /// Navigation command, CARLA code (2 follow lane, 3 left, 4 right, 5
    /// straight); any other code leaves the signal at raw 0.
    pub nav: u8,
    /// The engage input (a button held, or cruise control on), when the
    /// mapping binds one.
    pub engage: bool,
    /// The disengage (cancel) button held, when the mapping binds one.
    pub disengage: bool,
}

impl Default for VehicleSignals {
    fn default() -> Self {
        VehicleSignals {
            speed: 0.0,
            brake_pedal: false,
            accel_pedal: false,
            steer_override: false,
            nav: 2,
            engage: false,
            disengage: false,
        }
    }
}

/// What to do to one message's next frame (the simulator's faults).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Tamper {
    /// Do not send it (its counter does not move: the sender is silent).
    pub drop: bool,
    /// Send it with a wrong checksum.
    pub corrupt_checksum: bool,
    /// Send it with the counter it had last time.
    pub freeze_counter: bool,
}

/// The first slot of the grid `due + k × period` (k ≥ 1) after `now`: where
/// a periodic sender that was due at `due` and sent at `now` goes next.
pub fn next_on_grid(due: u64, period: u64, now: u64) -> u64 {
    let period = period.max(1);
    let k = now.saturating_sub(due) / period + 1;
    due.saturating_add(k.saturating_mul(period))
}

#[derive(Debug, Clone, Copy)]
struct Slot {
    message: usize,
    period_us: u64,
    next_us: u64,
    counter: u8,
}

/// The vehicle's transmitter: one slot per message the runtime receives.
#[derive(Debug, Clone)]
pub struct VehicleSender {
    db: Database,
    map: VehicleMapping,
    slots: Vec<Slot>,
    stats: SenderStats,
}

/// Write one runtime value, keeping the first clamp.
fn write(
    b: &Binding,
    db: &Database,
    data: &mut [u8],
    logical: &'static str,
    value: f64,
    clamped: &mut Option<(&'static str, Clamp)>,
) -> Result<(), VehicleError> {
    if !value.is_finite() {
        return Err(VehicleError::NonFinite { logical, value });
    }
    let c = b
        .write(db, data, value)
        .map_err(|source| VehicleError::Codec { logical, source })?;
    if c != Clamp::None && clamped.is_none() {
        *clamped = Some((logical, c));
    }
    Ok(())
}

impl VehicleSender {
    /// A sender of every message `map` reads from `db`, all first due at 0.
    pub fn new(db: Database, map: VehicleMapping) -> VehicleSender {
        let slots = map
            .rx_messages()
            .into_iter()
            .map(|message| Slot {
                message,
                period_us: db.messages()[message].period_us(),
                next_us: 0,
                counter: 0,
            })
            .collect();
        VehicleSender {
            db,
            map,
            slots,
            stats: SenderStats::default(),
        }
    }

    /// Frames sent, clamped and refused since construction.
    pub fn stats(&self) -> SenderStats {
        self.stats
    }

    /// The DBC.
    pub fn database(&self) -> &Database {
        &self.db
    }

    /// The mapping.
    pub fn mapping(&self) -> &VehicleMapping {
        &self.map
    }

    /// When the next frame is due, µs.
    pub fn next_due_us(&self) -> u64 {
        self.slots
            .iter()
            .map(|s| s.next_us)
            .min()
            .unwrap_or(u64::MAX)
    }

    /// One frame of message `message` carrying `signals`, with this counter
    /// (and a checksum, wrong when `corrupt`). `None` when
    /// [`VehicleSender::try_encode`] refuses it.
    pub fn encode(
        &self,
        message: usize,
        signals: &VehicleSignals,
        counter: u8,
        corrupt: bool,
    ) -> Option<CanFrame> {
        self.try_encode(message, signals, counter, corrupt)
            .ok()
            .map(|e| e.frame)
    }

    /// [`VehicleSender::encode`], saying why a frame is refused (a message
    /// outside the DBC, a NaN or infinite value) and which value was clamped.
    pub fn try_encode(
        &self,
        message: usize,
        signals: &VehicleSignals,
        counter: u8,
        corrupt: bool,
    ) -> Result<Encoded, VehicleError> {
        let (db, map) = (&self.db, &self.map);
        let m = db
            .messages()
            .get(message)
            .ok_or(VehicleError::UnknownMessage(message))?;
        let mut data = [0u8; MAX_PAYLOAD];
        let payload = data
            .get_mut(..usize::from(m.dlc))
            .ok_or(VehicleError::UnknownMessage(message))?;
        let mut clamped = None;
        if map.speed.message == message {
            write(
                &map.speed,
                db,
                payload,
                "rx.speed",
                signals.speed,
                &mut clamped,
            )?;
        }
        let pressed = [
            ("rx.brake_pedal", signals.brake_pedal),
            ("rx.accel_pedal", signals.accel_pedal),
            ("rx.steer_override", signals.steer_override),
        ];
        let controls = [
            (
                map.engage.engage.map(|(b, _)| b),
                "rx.engage",
                signals.engage,
            ),
            (map.engage.disengage, "rx.disengage", signals.disengage),
        ];
        for (b, logical, v) in controls {
            if let Some(b) = b
                && b.message == message
            {
                let v = if v { 1.0 } else { 0.0 };
                write(&b, db, payload, logical, v, &mut clamped)?;
            }
        }
        for (b, (logical, v)) in map.overrides().iter().zip(pressed) {
            if b.message == message {
                let v = if v { 1.0 } else { 0.0 };
                write(b, db, payload, logical, v, &mut clamped)?;
            }
        }
        if map.nav_command.message == message
            && let Some(v) = map.nav_value(signals.nav)
        {
            // The mapping checked at load that the signal holds each value.
            let c = map
                .nav_command
                .write_dbc(db, payload, v as f64)
                .map_err(|source| VehicleError::Codec {
                    logical: "rx.nav_command",
                    source,
                })?;
            if c != Clamp::None && clamped.is_none() {
                clamped = Some(("rx.nav_command", c));
            }
        }
        let protection = map.protection(message);
        e2e::protect(m, protection, payload, counter);
        if corrupt && let Some(cs) = protection.checksum.and_then(|i| m.signals.get(i)) {
            // Every bit of the checksum flipped: wrong under every scheme.
            let raw = cs.raw(payload);
            cs.put_raw(payload, !raw);
        }
        let frame =
            CanFrame::for_message(m, payload).ok_or(VehicleError::UnknownMessage(message))?;
        Ok(Encoded { frame, clamped })
    }

    fn send(&mut self, slot: usize, signals: &VehicleSignals, tamper: Tamper) -> Option<CanFrame> {
        let s = self.slots[slot];
        if tamper.drop {
            return None;
        }
        match self.try_encode(s.message, signals, s.counter, tamper.corrupt_checksum) {
            Ok(e) => {
                if !tamper.freeze_counter {
                    let step = self.map.protection(s.message).counter_step;
                    self.slots[slot].counter = s.counter.wrapping_add(step);
                }
                self.stats.sent += 1;
                if e.clamped.is_some() {
                    self.stats.clamped += 1;
                }
                Some(e.frame)
            }
            Err(e) => {
                self.stats.refused += 1;
                self.stats.last_error = Some(e);
                None
            }
        }
    }

    /// Every message due at `now` (µs): its frame, with `tamper(message)`
    /// applied, into `out`, in message order.
    pub fn poll(
        &mut self,
        now: u64,
        signals: &VehicleSignals,
        mut tamper: impl FnMut(usize) -> Tamper,
        out: &mut impl FnMut(CanFrame),
    ) {
        for i in 0..self.slots.len() {
            let s = self.slots[i];
            if now < s.next_us {
                continue;
            }
            self.slots[i].next_us = next_on_grid(s.next_us, s.period_us, now);
            if let Some(f) = self.send(i, signals, tamper(s.message)) {
                out(f);
            }
        }
    }

    /// The next frame of `message` now, out of its schedule (its counter
    /// moves on as for a scheduled one): for a test that alters a frame by
    /// hand. `None` when the runtime does not read that message.
    pub fn frame_now(&mut self, message: usize, signals: &VehicleSignals) -> Option<CanFrame> {
        let slot = self.slots.iter().position(|s| s.message == message)?;
        self.send(slot, signals, Tamper::default())
    }
}

/// The runtime's drive command as the vehicle reads it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveCommand {
    /// Steer, [−1, 1] (positive right, CARLA's sign).
    pub steer: f64,
    /// Throttle, [0, 1].
    pub throttle: f64,
    /// Brake, [0, 1].
    pub brake: f64,
    /// The runtime is in control.
    pub engaged: bool,
}

/// One frame from the runtime, read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FromRuntime {
    /// A drive command with a good checksum; `counter_ok` is false when its
    /// counter did not step by one (frozen, or frames lost).
    Drive {
        /// The command.
        command: DriveCommand,
        /// Its counter stepped by one.
        counter_ok: bool,
    },
    /// A status heartbeat with a good checksum.
    Status {
        /// The guard's state code, when the signal reads.
        guard_state: Option<u8>,
        /// Its counter stepped by one.
        counter_ok: bool,
    },
    /// A drive command or heartbeat whose checksum is wrong: ignored.
    BadChecksum,
    /// A frame of another message, an unknown id or a wrong length.
    Other,
}

/// What the receiver read since it was made.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReceiverStats {
    /// Drive commands read (good checksum).
    pub drive: u64,
    /// Heartbeats read (good checksum).
    pub status: u64,
    /// Drive commands and heartbeats with a bad checksum.
    pub bad_checksums: u64,
    /// Drive commands and heartbeats whose counter did not step by one.
    pub counter_errors: u64,
}

/// The vehicle's receiver of the runtime's frames.
#[derive(Debug, Clone)]
pub struct VehicleReceiver {
    db: Database,
    map: VehicleMapping,
    drive_check: e2e::CounterCheck,
    status_check: e2e::CounterCheck,
    stats: ReceiverStats,
}

impl VehicleReceiver {
    /// A receiver of the drive and status messages `map` names in `db`.
    pub fn new(db: Database, map: VehicleMapping) -> VehicleReceiver {
        // Every frame of the runtime's must step its counter: no loss tolerated.
        let check = |i: usize| {
            let p = e2e::Protection {
                max_lost: 0,
                ..*map.protection(i)
            };
            e2e::counter_check(&db.messages()[i], &p).unwrap_or(e2e::CounterCheck::new(4, 0))
        };
        let (drive_check, status_check) = (check(map.drive_message()), check(map.status_message()));
        VehicleReceiver {
            db,
            map,
            drive_check,
            status_check,
            stats: ReceiverStats::default(),
        }
    }

    /// What it read so far.
    pub fn stats(&self) -> ReceiverStats {
        self.stats
    }

    /// Read one frame from the bus.
    pub fn read(&mut self, f: &CanFrame) -> FromRuntime {
        let (db, map) = (&self.db, &self.map);
        let Some((mi, msg)) = db.by_id(f.id, f.extended) else {
            return FromRuntime::Other;
        };
        let data = f.payload();
        let ours = mi == map.drive_message() || mi == map.status_message();
        if !ours || data.len() != usize::from(msg.dlc) || f.fd != msg.fd {
            return FromRuntime::Other;
        }
        let protection = map.protection(mi);
        if e2e::checksum_ok(msg, protection, data) == Some(false) {
            self.stats.bad_checksums += 1;
            return FromRuntime::BadChecksum;
        }
        let check = if mi == map.drive_message() {
            &mut self.drive_check
        } else {
            &mut self.status_check
        };
        let counter_ok = e2e::counter(msg, protection, data)
            .is_none_or(|c| matches!(check.check(c), e2e::CounterStep::Accepted { .. }));
        self.stats.counter_errors += u64::from(!counter_ok);
        if mi == map.drive_message() {
            let read = |b: &Binding| b.read(db, data).ok().flatten().unwrap_or(f64::NAN);
            self.stats.drive += 1;
            FromRuntime::Drive {
                command: DriveCommand {
                    steer: read(&map.drive[0]),
                    throttle: read(&map.drive[1]),
                    brake: read(&map.drive[2]),
                    engaged: read(&map.drive[3]) >= 0.5,
                },
                counter_ok,
            }
        } else {
            self.stats.status += 1;
            FromRuntime::Status {
                guard_state: map.status[0].read(db, data).ok().flatten().map(|v| v as u8),
                counter_ok,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sender(dbc: &str, mapping: &str) -> VehicleSender {
        let db = Database::parse(dbc).unwrap();
        let map = VehicleMapping::parse(mapping, &db).unwrap();
        VehicleSender::new(db, map)
    }

    fn statedrive() -> VehicleSender {
        sender(crate::STATEDRIVE_DBC, crate::STATEDRIVE_MAPPING)
    }

    #[test]
    fn each_message_goes_out_on_its_cycle_with_counters_and_checksums() {
        let mut s = statedrive();
        let signals = VehicleSignals {
            speed: 4.2,
            nav: 4,
            ..VehicleSignals::default()
        };
        let mut seen: Vec<(u64, CanFrame)> = Vec::new();
        let mut t = 0;
        while t < 1_000_000 {
            s.poll(t, &signals, |_| Tamper::default(), &mut |f| {
                seen.push((t, f))
            });
            t = s.next_due_us();
        }
        let count = |id: u32| seen.iter().filter(|(_, f)| f.id == id).count();
        // VEHICLE_SPEED 10 ms, DRIVER_OVERRIDES 20 ms, NAV_COMMAND 100 ms.
        assert_eq!((count(0x1A0), count(0x1A4), count(0x1B0)), (100, 50, 10));
        let db = s.database().clone();
        let map = s.mapping().clone();
        for (t, f) in &seen {
            let (mi, m) = db.by_id(f.id, f.extended).unwrap();
            assert_eq!(t % m.period_us(), 0, "on the grid");
            assert_eq!(
                e2e::checksum_ok(m, &e2e::Protection::default_for(m), f.payload()),
                Some(true)
            );
            if mi == map.speed.message {
                let v = map.speed.read(&db, f.payload()).unwrap().unwrap();
                assert!((v - 4.2).abs() < 0.006);
            }
            if mi == map.nav_command.message {
                let raw = map.nav_command.read(&db, f.payload()).unwrap().unwrap();
                assert_eq!(map.nav_code(raw as i64), Some(4));
            }
        }
        let speed: Vec<u8> = seen
            .iter()
            .filter(|(_, f)| f.id == 0x1A0)
            .map(|(_, f)| {
                e2e::counter(
                    db.by_id(0x1A0, false).unwrap().1,
                    &e2e::Protection::default_for(db.by_id(0x1A0, false).unwrap().1),
                    f.payload(),
                )
                .unwrap()
            })
            .collect();
        assert!(speed.windows(2).all(|w| w[1] == (w[0] + 1) % 16));
    }

    #[test]
    fn a_message_with_several_inputs_is_one_frame_with_all_of_them() {
        // production_example puts the three override bits in PEDALS.
        let mut s = sender(
            include_str!("../production_example.dbc"),
            include_str!("../mappings/production_example.toml"),
        );
        let signals = VehicleSignals {
            brake_pedal: true,
            steer_override: true,
            ..VehicleSignals::default()
        };
        let mut frames = Vec::new();
        s.poll(0, &signals, |_| Tamper::default(), &mut |f| frames.push(f));
        let (db, map) = (s.database().clone(), s.mapping().clone());
        let pedals: Vec<&CanFrame> = frames
            .iter()
            .filter(|f| db.by_id(f.id, f.extended).unwrap().0 == map.brake_pedal.message)
            .collect();
        assert_eq!(pedals.len(), 1, "one PEDALS frame, not one per override");
        let read = |b: &Binding| b.read(&db, pedals[0].payload()).unwrap().unwrap();
        assert_eq!(
            (
                read(&map.brake_pedal),
                read(&map.accel_pedal),
                read(&map.steer_override)
            ),
            (1.0, 0.0, 1.0)
        );
        assert_eq!(frames.len(), map.rx_messages().len());
    }

    #[test]
    fn a_late_poll_sends_once_and_keeps_its_grid() {
        let mut s = statedrive();
        let sig = VehicleSignals::default();
        let mut n = 0;
        s.poll(0, &sig, |_| Tamper::default(), &mut |_| n += 1);
        assert_eq!(n, 3);
        n = 0;
        // 95 ms late for the 10 ms speed message: one frame, then the next
        // slot of its grid, 110 ms.
        s.poll(105_000, &sig, |_| Tamper::default(), &mut |_| n += 1);
        assert_eq!(n, 3, "speed, overrides and nav once each");
        assert_eq!(s.next_due_us(), 110_000);
        assert_eq!(next_on_grid(0, 50, 0), 50);
        assert_eq!(next_on_grid(100, 50, 260), 300);
        assert_eq!(next_on_grid(100, 50, 299), 300);
        assert_eq!(next_on_grid(100, 50, 300), 350);
    }

    #[test]
    fn tampering_drops_corrupts_and_freezes() {
        let mut s = statedrive();
        let sig = VehicleSignals::default();
        let speed = s.mapping().speed.message;
        let db = s.database().clone();
        let m = db.messages()[speed].clone();
        let mut got = Vec::new();
        for (t, tamper) in [
            (0, Tamper::default()),
            (
                10_000,
                Tamper {
                    drop: true,
                    ..Tamper::default()
                },
            ),
            (
                20_000,
                Tamper {
                    corrupt_checksum: true,
                    freeze_counter: true,
                    ..Tamper::default()
                },
            ),
            (30_000, Tamper::default()),
        ] {
            s.poll(
                t,
                &sig,
                |mi| {
                    if mi == speed {
                        tamper
                    } else {
                        Tamper::default()
                    }
                },
                &mut |f| {
                    if f.id == m.id {
                        got.push(f)
                    }
                },
            );
        }
        assert_eq!(got.len(), 3, "the dropped frame is not sent");
        let counters: Vec<u8> = got
            .iter()
            .map(|f| e2e::counter(&m, &e2e::Protection::default_for(&m), f.payload()).unwrap())
            .collect();
        // 0, then (dropped: no step) 1 corrupted and frozen, then 1 again.
        assert_eq!(counters, [0, 1, 1]);
        assert_eq!(
            e2e::checksum_ok(&m, &e2e::Protection::default_for(&m), got[1].payload()),
            Some(false)
        );
        assert_eq!(
            e2e::checksum_ok(&m, &e2e::Protection::default_for(&m), got[2].payload()),
            Some(true)
        );
        let f = s.frame_now(speed, &sig).unwrap();
        assert_eq!(
            e2e::counter(&m, &e2e::Protection::default_for(&m), f.payload()),
            Some(2)
        );
    }

    #[test]
    fn out_of_range_speeds_clamp_with_a_report_and_non_finite_ones_are_refused() {
        let mut s = statedrive();
        let speed = s.mapping().speed.message;
        let db = s.database().clone();
        let read = |f: &CanFrame, s: &VehicleSender| {
            s.mapping().speed.read(&db, f.payload()).unwrap().unwrap()
        };
        // 1e39 m/s on the 16-bit [0, 655.35] signal: its maximum, reported.
        let fast = VehicleSignals {
            speed: 1e39,
            ..VehicleSignals::default()
        };
        let e = s.try_encode(speed, &fast, 0, false).unwrap();
        assert_eq!(e.clamped, Some(("rx.speed", Clamp::High)));
        assert!((read(&e.frame, &s) - 655.35).abs() < 1e-9);
        // NaN and infinities: refused, never 0 m/s on the bus.
        for bad in [
            f64::NAN,
            f64::INFINITY,
            f64::from(f32::MAX) * 10.0 * f64::INFINITY,
        ] {
            let sig = VehicleSignals {
                speed: bad,
                ..VehicleSignals::default()
            };
            assert!(matches!(
                s.try_encode(speed, &sig, 0, false),
                Err(VehicleError::NonFinite {
                    logical: "rx.speed",
                    ..
                })
            ));
            assert_eq!(s.encode(speed, &sig, 0, false), None);
        }
        // Scheduled: the speed frame is not sent, the others are; counted.
        let inf = VehicleSignals {
            speed: f64::INFINITY,
            ..VehicleSignals::default()
        };
        let mut ids = Vec::new();
        s.poll(0, &inf, |_| Tamper::default(), &mut |f| ids.push(f.id));
        assert_eq!(ids, [0x1A4, 0x1B0]);
        let st = s.stats();
        assert_eq!((st.sent, st.clamped, st.refused), (2, 0, 1));
        s.poll(10_000, &fast, |_| Tamper::default(), &mut |f| {
            ids.push(f.id)
        });
        assert_eq!(s.stats().clamped, 1);
        // The refused frame did not step the counter: 0 went out at 10 ms.
        let f = s.frame_now(speed, &VehicleSignals::default()).unwrap();
        assert_eq!(
            e2e::counter(
                &db.messages()[speed],
                &e2e::Protection::default_for(&db.messages()[speed]),
                f.payload()
            ),
            Some(1)
        );
    }

    #[test]
    fn a_speed_beyond_f32_on_a_float_signal_clamps_instead_of_infinity() {
        let dbc = crate::STATEDRIVE_DBC
            .replace(
                "BO_ 416 VEHICLE_SPEED: 4 VEHICLE",
                "BO_ 416 VEHICLE_SPEED: 8 VEHICLE",
            )
            .replace(
                "SG_ SPEED : 16|16@1+ (0.01,0) [0|655.35]",
                "SG_ SPEED : 32|32@1- (1,0) [0|0]",
            )
            .replace(
                "VAL_ 432 COMMAND",
                "SIG_VALTYPE_ 416 SPEED : 1;\nVAL_ 432 COMMAND",
            );
        let s = sender(&dbc, crate::STATEDRIVE_MAPPING);
        let speed = s.mapping().speed.message;
        assert_eq!(
            s.database().messages()[speed].signals[s.mapping().speed.signal].kind,
            crate::layout::ValueKind::Float32
        );
        let sig = VehicleSignals {
            speed: 1e39,
            ..VehicleSignals::default()
        };
        let e = s.try_encode(speed, &sig, 0, false).unwrap();
        assert_eq!(e.clamped, Some(("rx.speed", Clamp::High)));
        let v = s
            .mapping()
            .speed
            .read(s.database(), e.frame.payload())
            .unwrap()
            .unwrap();
        assert_eq!(v, f64::from(f32::MAX));
    }

    /// A drive command as the runtime encodes it: values, counter, checksum.
    fn drive_frame(db: &Database, map: &VehicleMapping, v: [f64; 4], counter: u8) -> CanFrame {
        let mi = map.drive_message();
        let msg = &db.messages()[mi];
        let mut data = vec![0u8; usize::from(msg.dlc)];
        for (b, x) in map.drive[..4].iter().zip(v) {
            b.write(db, &mut data, x).unwrap();
        }
        e2e::protect(msg, &e2e::Protection::default_for(msg), &mut data, counter);
        CanFrame::new(msg.id, msg.extended, &data).unwrap()
    }

    #[test]
    fn the_receiver_reads_drive_commands_and_counts_bad_checksums_and_counters() {
        let s = statedrive();
        let (db, map) = (s.database().clone(), s.mapping().clone());
        let mut r = VehicleReceiver::new(db.clone(), map.clone());
        let f0 = drive_frame(&db, &map, [-0.25, 0.5, 0.0, 1.0], 0);
        match r.read(&f0) {
            FromRuntime::Drive {
                command,
                counter_ok: true,
            } => {
                assert!((command.steer + 0.25).abs() < 1e-3, "{command:?}");
                assert!((command.throttle - 0.5).abs() < 1e-3, "{command:?}");
                assert!(command.brake.abs() < 1e-3 && command.engaged, "{command:?}");
            }
            other => panic!("{other:?}"),
        }
        // The next counter is fine; the same counter again is not.
        let f1 = drive_frame(&db, &map, [0.0, 0.0, 0.3, 0.0], 1);
        assert!(
            matches!(r.read(&f1), FromRuntime::Drive { counter_ok: true, command } if !command.engaged)
        );
        assert!(matches!(
            r.read(&f1),
            FromRuntime::Drive {
                counter_ok: false,
                ..
            }
        ));
        // A flipped payload bit breaks the checksum: ignored and counted.
        let mut bad = f1.payload().to_vec();
        bad[0] ^= 0x01;
        let bad = CanFrame::new(f1.id, f1.extended, &bad).unwrap();
        assert_eq!(r.read(&bad), FromRuntime::BadChecksum);
        // The vehicle's own frames are not the runtime's.
        let mut vs = statedrive();
        let speed = vs
            .frame_now(map.speed.message, &VehicleSignals::default())
            .unwrap();
        assert_eq!(r.read(&speed), FromRuntime::Other);
        assert_eq!(
            r.stats(),
            ReceiverStats {
                drive: 3,
                status: 0,
                bad_checksums: 1,
                counter_errors: 1,
            }
        );
    }
}
