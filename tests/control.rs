//! The control loop with a manual clock and a scripted policy: timeouts,
//! engagement, overrides, command switches, rejected frames, no throttle
//! while not engaged. The [`statedrive::Runtime`] runs in lockstep with the
//! vehicle-side sender: frames go through the real RX path (the RX-check
//! table: DBC, counters, checksums) and commands through the real TX path.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use statedrive::control::guard::{Faults, Mode, Reason};
use statedrive::io::can::TxEncoder;
use statedrive::model::contract::Command;
use statedrive::model::policy::{PolicyInput, PolicyOutput, ScriptedPolicy};
use statedrive_can::e2e;

mod support;
use support::lockstep::{Event, Lockstep};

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
type Rig = Lockstep<ScriptedPolicy<Script>>;

fn rig() -> Rig {
    Lockstep::new(ScriptedPolicy::new(go as Script), TICK)
}

fn engaged() -> Rig {
    let mut r = rig();
    for _ in 0..5 {
        r.tick(true);
    }
    assert_eq!(r.tick(false).guard.mode, Mode::Engaged);
    r
}

#[test]
fn never_engages_without_inputs_and_never_throttles_while_disengaged() {
    let mut r = rig();
    // A silent bus: the runtime asks to engage every tick and never may.
    r.silent = true;
    for _ in 0..100 {
        let out = r.tick(true);
        assert_eq!(out.guard.mode, Mode::Disengaged);
        assert!(out.guard.faults.contains(Faults::SPEED_STALE));
        assert_eq!(out.guard.command.throttle(), 0.0);
        assert!(!out.guard.command.engaged());
    }
}

#[test]
fn a_stale_speed_soft_disables_on_the_first_tick_after_the_timeout() {
    let mut r = engaged();
    let timeout = r.rt.controller().timeouts().speed_us;
    assert_eq!(timeout, 100_000, "10 periods of the 10 ms VEHICLE_SPEED");
    // Speed stops after the frame sent with the last tick; the others go on.
    let last_speed = r.now();
    r.mute = Some(r.vehicle.mapping().speed.message);
    let mut first_soft = None;
    for _ in 0..10 {
        let out = r.tick(false);
        let age = r.now() - last_speed;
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
    }
    assert_eq!(
        first_soft,
        Some(150_000),
        "the first tick after 100 ms (ticks are 50 ms)"
    );
    // Speed returns: still no throttle until a new engage request, which
    // is honoured once the soft disable has run its course (fault).
    r.mute = None;
    let mut mode = Mode::SoftDisable;
    for _ in 0..60 {
        let out = r.tick(false);
        assert_ne!(out.guard.mode, Mode::Engaged);
        assert_eq!(out.guard.command.throttle(), 0.0);
        mode = out.guard.mode;
    }
    assert_eq!(mode, Mode::Fault);
    let out = r.tick(true);
    assert_eq!(out.guard.mode, Mode::Engaged);
}

#[test]
fn a_driver_override_disengages_on_the_same_tick() {
    let mut r = engaged();
    r.signals.brake_pedal = true;
    // The DRIVER_OVERRIDES frame at the tick's time goes out before it.
    let out = r.tick(false);
    assert_eq!(out.guard.mode, Mode::Disengaged);
    assert_eq!(out.guard.transition.unwrap().reason, Reason::DriverOverride);
    assert!(!out.guard.command.engaged());
}

#[test]
fn a_navigation_change_runs_the_new_branch_on_the_next_tick() {
    let mut r = engaged();
    assert_eq!(r.tick(false).command, Command::FollowLane);
    // NAV_COMMAND goes out every 100 ms: send the change now, between ticks.
    r.signals.nav = 3;
    let nav = r.vehicle.mapping().nav_command.message;
    let f = r.vehicle.frame_now(nav, &r.signals).unwrap();
    let t = r.now();
    r.rt.receive(&f, t).unwrap();
    let out = r.tick(false);
    assert_eq!(out.command, Command::Left);
    assert!(
        out.guard.command.steer() < 0.1,
        "steering toward the left branch's output"
    );
}

#[test]
fn a_command_without_a_branch_or_an_unknown_code_is_a_fault() {
    let mut r = engaged();
    // Code 9 is outside the DBC's range, so the codec would clamp it: put
    // the raw byte in by hand and fix the checksum.
    let nav = r.vehicle.mapping().nav_command.message;
    let mut f = r.vehicle.frame_now(nav, &r.signals).unwrap();
    f.data[2] = 9;
    let m = r.rt.rx().database().messages()[nav].clone();
    f.data[0] = e2e::checksum(
        &m,
        &statedrive_can::e2e::Protection::default_for(&m),
        f.payload(),
    )
    .unwrap() as u8;
    let t = r.now();
    r.rt.receive(&f, t).unwrap();
    // The vehicle's next regular NAV_COMMAND must not overwrite it first.
    r.mute = Some(nav);
    let out = r.tick(false);
    assert!(out.guard.faults.contains(Faults::NAV_INVALID));
    assert_eq!(out.guard.mode, Mode::SoftDisable);
}

#[test]
fn a_bad_checksum_is_rejected_counted_and_soft_disables() {
    let mut r = engaged();
    let speed = r.vehicle.mapping().speed.message;
    let mut f = r.vehicle.frame_now(speed, &r.signals).unwrap();
    f.data[2] ^= 0x40; // corrupt the speed, keep the old checksum
    let t = r.now();
    assert_eq!(r.rt.receive(&f, t), Err(e2e::Reject::BadChecksum));
    assert_eq!(r.rt.rx().rejects.get(e2e::Reject::BadChecksum), 1);
    let out = r.tick(false);
    assert!(out.guard.faults.contains(Faults::RX_REJECTED));
    assert_eq!(out.guard.mode, Mode::SoftDisable);
    // The rejected value was not used.
    assert!((r.rt.rx().inputs().speed.unwrap().value - 5.0).abs() < 0.01);
}

#[test]
fn a_frozen_counter_is_rejected() {
    let mut r = engaged();
    let speed = r.vehicle.mapping().speed.message;
    let f = r.vehicle.frame_now(speed, &r.signals).unwrap();
    let t = r.now();
    r.rt.receive(&f, t).unwrap();
    assert_eq!(r.rt.receive(&f, t), Err(e2e::Reject::CounterFrozen));
}

#[test]
fn the_tx_path_encodes_the_guarded_command() {
    let mut r = engaged();
    let out = r.tick(false);
    let mut tx = TxEncoder::new();
    let db = r.rt.rx().database().clone();
    let map = r.rt.rx().mapping().clone();
    let f = tx.drive(&db, &map, &out.guard.command).unwrap();
    let m = &db.messages()[map.drive_message()];
    let back = |name: &str| {
        m.decode_signal(m.signal_index(name).unwrap(), f.payload())
            .unwrap()
            .unwrap()
    };
    assert!((back("THROTTLE") - f64::from(out.guard.command.throttle())).abs() < 1e-4);
    assert_eq!(back("ENGAGED"), 1.0);
    assert_eq!(
        e2e::checksum(
            m,
            &statedrive_can::e2e::Protection::default_for(m),
            f.payload()
        ),
        Some(u16::from(f.data[0]))
    );
    // And the runtime puts exactly that command on the bus at its next slot.
    let mut sent = None;
    let until = r.now() + 50_000;
    r.run_until(until, |_, e| {
        if let Event::Poll(p) = e
            && let Some(f) = p.tx.iter().find(|f| f.id == m.id)
        {
            sent.get_or_insert(*f);
        }
    });
    let sent = sent.expect("a drive command within one period");
    let value = m
        .decode_signal(m.signal_index("THROTTLE").unwrap(), sent.payload())
        .unwrap()
        .unwrap();
    assert!(value > 0.0, "engaged and throttling on the bus");
}

/// The default interface with the three override signals in three messages
/// of their own cycle times (20, 50, 100 ms), as some vehicles send them.
fn split_overrides() -> (
    statedrive_can::database::Database,
    statedrive_can::mapping::VehicleMapping,
) {
    let one = |id: u32, name: &str, signal: &str| {
        format!(
            "BO_ {id} {name}: 2 VEHICLE\n SG_ CHECKSUM : 0|8@1+ (1,0) [0|255] \"\" RUNTIME\n \
             SG_ COUNTER : 8|4@1+ (1,0) [0|15] \"\" RUNTIME\n \
             SG_ {signal} : 12|1@1+ (1,0) [0|1] \"\" RUNTIME\n"
        )
    };
    let dbc = statedrive_can::STATEDRIVE_DBC;
    let (start, end) = (
        dbc.find("BO_ 420 DRIVER_OVERRIDES").unwrap(),
        dbc.find("BO_ 432 NAV_COMMAND").unwrap(),
    );
    let dbc = format!(
        "{}{}\n{}\n{}\n{}BA_ \"GenMsgCycleTime\" BO_ 421 50;\nBA_ \"GenMsgCycleTime\" BO_ 422 100;\n",
        &dbc[..start],
        one(420, "BRAKE", "BRAKE_PEDAL"),
        one(421, "GAS", "ACCEL_PEDAL"),
        one(422, "EPS", "STEER_OVERRIDE"),
        &dbc[end..]
    );
    let db = statedrive_can::database::Database::parse(&dbc).unwrap();
    // Without the engage buttons (they live in DRIVER_OVERRIDES, split here).
    let full = statedrive_can::STATEDRIVE_MAPPING;
    let (a, b) = (
        full.find("[rx.engage]").unwrap(),
        full.find("[rx.nav_command]").unwrap(),
    );
    let mapping = format!("{}{}", &full[..a], &full[b..])
        .replace(
            "message = \"DRIVER_OVERRIDES\"\nsignal = \"ACCEL_PEDAL\"",
            "message = \"GAS\"\nsignal = \"ACCEL_PEDAL\"",
        )
        .replace(
            "message = \"DRIVER_OVERRIDES\"\nsignal = \"STEER_OVERRIDE\"",
            "message = \"EPS\"\nsignal = \"STEER_OVERRIDE\"",
        )
        .replace("DRIVER_OVERRIDES", "BRAKE");
    let map = statedrive_can::mapping::VehicleMapping::parse(&mapping, &db).unwrap();
    (db, map)
}

#[test]
fn every_override_message_counts_for_the_override_timeout() {
    let (db, map) = split_overrides();
    for (message, timeout) in [("BRAKE", 200_000), ("GAS", 500_000), ("EPS", 1_000_000)] {
        let mut r = Lockstep::with(
            ScriptedPolicy::new(go as Script),
            statedrive::control::config::VehicleConfig::default(),
            db.clone(),
            map.clone(),
            TICK,
        );
        assert_eq!(
            r.rt.controller().timeouts().overrides_us,
            [200_000, 500_000, 1_000_000]
        );
        for _ in 0..5 {
            r.tick(true);
        }
        assert_eq!(r.tick(false).guard.mode, Mode::Engaged, "{message}");
        // That one message stops; the others go on.
        let (mi, _) = db.by_name(message).unwrap();
        r.mute = Some(mi);
        let last = r.now();
        let mut soft_at = None;
        while soft_at.is_none() && r.now() < last + 2_000_000 {
            let out = r.tick(false);
            if out.guard.mode == Mode::SoftDisable {
                assert!(out.health.contains(Faults::OVERRIDES_STALE), "{message}");
                soft_at = Some(r.now());
            }
        }
        // Its last frame went out on its own cycle (a tenth of the timeout)
        // at or before the last engaged tick; the first 50 ms tick more than
        // its timeout after that frame sees it stale.
        let period = timeout / 10;
        let last_frame = last / period * period;
        let expect = (last_frame + timeout) / TICK * TICK + TICK;
        assert_eq!(soft_at, Some(expect), "{message}: timeout {timeout}");
    }
}
