//! The control loop with a manual clock and a scripted policy: timeouts,
//! engagement, overrides, command switches, rejected frames, no throttle
//! while not engaged. Frames go through the real RX path (DBC, counters,
//! checksums) and commands through the real TX path.

use statedrive::can_io::{RxStore, TxEncoder};
use statedrive::clock::{ManualClock, now_us};
use statedrive::config::VehicleConfig;
use statedrive::contract::Command;
use statedrive::control::{Controller, TickInput};
use statedrive::guard::{Faults, Mode, Reason};
use statedrive::policy::{PolicyInput, PolicyOutput, ScriptedPolicy};
use statedrive::preprocess::Frame;
use statedrive_can::e2e;

mod support;
use support::bus::Vehicle;

const TICK: u64 = 50_000; // 20 Hz camera

fn go(input: &PolicyInput<'_>) -> PolicyOutput {
    PolicyOutput {
        stop: [0.0; 3],
        steer: if input.command == Command::Left {
            -0.5
        } else {
            0.1
        },
        throttle: 0.6,
        brake: 0.0,
        ..PolicyOutput::default()
    }
}

type Script = fn(&PolicyInput<'_>) -> PolicyOutput;

struct Rig {
    vehicle: Vehicle,
    rx: RxStore,
    ctl: Controller<ScriptedPolicy<Script>>,
    clock: ManualClock,
    pixels: Vec<u8>,
    seq: u64,
}

impl Rig {
    fn new() -> Rig {
        let vehicle = Vehicle::new();
        let rx = RxStore::new(vehicle.db.clone(), vehicle.map.clone());
        let policy = ScriptedPolicy::new(go as Script);
        let ctl = Controller::new(policy, VehicleConfig::default(), &rx);
        Rig {
            vehicle,
            rx,
            ctl,
            clock: ManualClock::at(0),
            pixels: vec![0; 8 * 6 * 3],
            seq: 0,
        }
    }

    fn tick(&mut self, engage: bool) -> statedrive::control::TickOutput {
        let now = now_us(&self.clock);
        self.seq += 1;
        let input = TickInput {
            frame: Frame {
                width: 8,
                height: 6,
                rgb: &self.pixels,
            },
            frame_seq: self.seq,
            frame_at_us: now,
            engage_request: engage,
            io_faults: statedrive::guard::Faults::NONE,
        };
        self.ctl.step(&self.rx, &input, now)
    }

    /// Vehicle sends, clock moves a tick, runtime ticks.
    fn drive(&mut self, engage: bool) -> statedrive::control::TickOutput {
        let now = now_us(&self.clock);
        self.vehicle.send_all(&mut self.rx, now);
        let out = self.tick(engage);
        self.clock.advance(TICK);
        out
    }

    fn engaged() -> Rig {
        let mut r = Rig::new();
        for _ in 0..5 {
            r.drive(true);
        }
        assert_eq!(r.drive(false).guard.mode, Mode::Engaged);
        r
    }
}

#[test]
fn never_engages_without_inputs_and_never_throttles_while_disengaged() {
    let mut r = Rig::new();
    // A silent bus: the runtime asks to engage every tick and never may.
    for _ in 0..100 {
        let out = r.tick(true);
        r.clock.advance(TICK);
        assert_eq!(out.guard.mode, Mode::Disengaged);
        assert!(out.guard.faults.contains(Faults::SPEED_STALE));
        assert_eq!(out.guard.command.throttle(), 0.0);
        assert!(!out.guard.command.engaged());
    }
}

#[test]
fn a_stale_speed_soft_disables_on_the_first_tick_after_the_timeout() {
    let mut r = Rig::engaged();
    let timeout = r.ctl.speed_timeout_us();
    assert_eq!(timeout, 100_000, "10 periods of the 10 ms VEHICLE_SPEED");
    // Speed stops; the others go on.
    let last_speed = now_us(&r.clock);
    r.vehicle.send_all(&mut r.rx, last_speed);
    let mut first_soft = None;
    for _ in 0..10 {
        let now = now_us(&r.clock);
        for w in 1..3 {
            let f = r.vehicle.frame(w);
            r.rx.handle(&f, now).unwrap();
        }
        let out = r.tick(false);
        let age = now - last_speed;
        if age <= timeout {
            assert_eq!(out.guard.mode, Mode::Engaged, "age {age}");
        } else if first_soft.is_none() {
            assert_eq!(out.guard.mode, Mode::SoftDisable, "age {age}");
            assert_eq!(
                out.guard.transition.unwrap().reason,
                Reason::Fault(Faults::SPEED_STALE)
            );
            assert_eq!(out.guard.command.throttle(), 0.0);
            assert!(out.guard.command.brake() > 0.0);
            first_soft = Some(age);
        } else {
            assert_eq!(out.guard.command.throttle(), 0.0, "never throttle again");
        }
        r.clock.advance(TICK);
    }
    assert_eq!(
        first_soft,
        Some(150_000),
        "the first tick after 100 ms (ticks are 50 ms)"
    );
    // Speed returns: still no throttle until a new engage request, which
    // is honoured once the soft disable has run its course (fault).
    let mut mode = Mode::SoftDisable;
    for _ in 0..60 {
        let out = r.drive(false);
        assert_ne!(out.guard.mode, Mode::Engaged);
        assert_eq!(out.guard.command.throttle(), 0.0);
        mode = out.guard.mode;
    }
    assert_eq!(mode, Mode::Fault);
    let out = r.drive(true);
    assert_eq!(out.guard.mode, Mode::Engaged);
}

#[test]
fn a_driver_override_disengages_on_the_same_tick() {
    let mut r = Rig::engaged();
    r.vehicle.brake_pedal = true;
    let out = r.drive(false);
    assert_eq!(out.guard.mode, Mode::Disengaged);
    assert_eq!(out.guard.transition.unwrap().reason, Reason::DriverOverride);
    assert!(!out.guard.command.engaged());
}

#[test]
fn a_navigation_change_runs_the_new_branch_on_the_next_tick() {
    let mut r = Rig::engaged();
    assert_eq!(r.drive(false).command, Command::FollowLane);
    r.vehicle.nav = 3;
    let out = r.drive(false);
    assert_eq!(out.command, Command::Left);
    assert!(
        out.guard.command.steer() < 0.1,
        "steering toward the left branch's output"
    );
}

#[test]
fn a_command_without_a_branch_or_an_unknown_code_is_a_fault() {
    let mut r = Rig::engaged();
    // Code 9 is outside the DBC's range, so the codec would clamp it: put
    // the raw byte in by hand and fix the checksum.
    let now = now_us(&r.clock);
    r.vehicle.send_all(&mut r.rx, now);
    let mut f = r.vehicle.frame(2);
    f.data[2] = 9;
    let m = r.rx.database().by_id(f.id, false).unwrap().1.clone();
    f.data[0] = e2e::checksum(&m, f.payload()).unwrap();
    r.rx.handle(&f, now).unwrap();
    let out = r.tick(false);
    assert!(out.guard.faults.contains(Faults::NAV_INVALID));
    assert_eq!(out.guard.mode, Mode::SoftDisable);
}

#[test]
fn a_bad_checksum_is_rejected_counted_and_soft_disables() {
    let mut r = Rig::engaged();
    let now = now_us(&r.clock);
    let mut f = r.vehicle.frame(0);
    f.data[2] ^= 0x40; // corrupt the speed, keep the old checksum
    assert_eq!(r.rx.handle(&f, now), Err(e2e::Reject::BadChecksum));
    assert_eq!(r.rx.rejects.get(e2e::Reject::BadChecksum), 1);
    let out = r.tick(false);
    assert!(out.guard.faults.contains(Faults::RX_REJECTED));
    assert_eq!(out.guard.mode, Mode::SoftDisable);
    // The rejected value was not used.
    assert!((r.rx.speed.unwrap().value - 5.0).abs() < 0.01);
}

#[test]
fn a_frozen_counter_is_rejected() {
    let mut r = Rig::engaged();
    let now = now_us(&r.clock);
    let f = r.vehicle.frame(0);
    r.rx.handle(&f, now).unwrap();
    assert_eq!(r.rx.handle(&f, now), Err(e2e::Reject::CounterFrozen));
}

#[test]
fn the_tx_path_encodes_the_guarded_command() {
    let mut r = Rig::engaged();
    let out = r.drive(false);
    let mut tx = TxEncoder::new();
    let db = r.rx.database().clone();
    let map = r.rx.mapping().clone();
    let f = tx.drive(&db, &map, &out.guard.command).unwrap();
    let m = &db.messages()[map.drive_message()];
    let back = |name: &str| {
        m.decode_signal(m.signal_index(name).unwrap(), f.payload())
            .unwrap()
            .unwrap()
    };
    assert!((back("THROTTLE") - f64::from(out.guard.command.throttle())).abs() < 1e-4);
    assert_eq!(back("ENGAGED"), 1.0);
    assert_eq!(e2e::checksum(m, f.payload()), Some(f.data[0]));
}
