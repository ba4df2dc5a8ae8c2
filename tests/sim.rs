//! The vehicle simulator against the [`statedrive::Runtime`] on an
//! in-memory bus and a manual clock, 1 ms steps, a 20 Hz camera: what the
//! HIL scenarios check on vcan, here without a kernel. (Built with the
//! `sim` feature.)
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use statedrive::Runtime;
use statedrive::control::config::VehicleConfig;
use statedrive::control::guard::{Faults, Mode};
use statedrive::driver::{Driver, Engage, lockstep};
use statedrive::model::contract::Command;
use statedrive::model::policy::{PolicyInput, PolicyOutput, ScriptedPolicy};
use statedrive::sim::{Bench, Fault, FaultKind, Message, VehicleSim};
use statedrive_can::database::Database;
use statedrive_can::e2e;
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::VehicleMapping;

mod support;
use support::lockstep::{CAMERA, interface};

fn go(_: &PolicyInput<'_>) -> PolicyOutput {
    PolicyOutput {
        throttle: 0.4,
        ..PolicyOutput::default()
    }
}

/// Steer by branch, as `statedrive run --policy scripted:…` does.
fn by_branch(input: &PolicyInput<'_>) -> PolicyOutput {
    PolicyOutput {
        throttle: 0.4,
        steer: match input.command {
            Command::Left => -0.5,
            _ => 0.0,
        },
        ..PolicyOutput::default()
    }
}

/// The runtime and the simulator, 1 ms steps, a 20 Hz camera; returns the
/// simulator and the modes per tick.
fn hil(
    sim_setup: impl FnOnce(&mut VehicleSim),
    seconds: f64,
) -> (VehicleSim, Vec<(u64, Mode, Faults)>) {
    hil_with(go, sim_setup, seconds)
}

fn hil_with(
    policy: fn(&PolicyInput<'_>) -> PolicyOutput,
    sim_setup: impl FnOnce(&mut VehicleSim),
    seconds: f64,
) -> (VehicleSim, Vec<(u64, Mode, Faults)>) {
    hil_run(policy, sim_setup, seconds, true)
}

/// [`hil_with`], asking to engage (as `--engage` does) until engaged once
/// when `request`, else never (the vehicle's engage button must).
fn hil_run(
    policy: fn(&PolicyInput<'_>) -> PolicyOutput,
    sim_setup: impl FnOnce(&mut VehicleSim),
    seconds: f64,
    request: bool,
) -> (VehicleSim, Vec<(u64, Mode, Faults)>) {
    let (db, map) = interface();
    let mut sim = VehicleSim::new(db.clone(), map.clone(), 5.0);
    sim_setup(&mut sim);
    let rt = Runtime::new(
        ScriptedPolicy::new(policy),
        VehicleConfig::default(),
        db,
        map,
        CAMERA,
    );
    // The driver's engage policy: until engaged once, as `--engage` does.
    let mut driver = Driver::new(rt, if request { Engage::Once } else { Engage::Never });
    let mut bench = Bench::new(sim, CAMERA, 50_000);
    let Ok(()) = lockstep(&mut driver, &mut bench, (seconds * 1e6) as u64);
    (bench.sim, bench.ticks)
}

#[test]
fn nominal_drive_engages_and_speeds_up_with_valid_frames() {
    let (sim, modes) = hil(|_| {}, 3.0);
    assert!(modes.iter().any(|m| m.1 == Mode::Engaged));
    assert_eq!(sim.view.bad_checksums, 0);
    assert_eq!(sim.view.counter_errors, 0);
    assert_eq!(sim.view.drive_frames, 60);
    assert_eq!(sim.view.status_frames, 30);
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
    e2e::protect(
        msg,
        &statedrive_can::e2e::Protection::default_for(msg),
        &mut data,
        counter,
    );
    CanFrame::new(msg.id, msg.extended, &data).unwrap()
}

#[test]
fn a_navigation_change_shows_as_the_new_branchs_steer() {
    // The change at 1.000 s: the NAV frame goes out at 1.000 s (every
    // 100 ms from 0), the tick at 1.000 s runs the left branch, its
    // command goes out in that poll (a drive slot every 50 ms from 0).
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
fn the_engage_button_engages_and_the_cancel_button_disengages() {
    let press = |kind, from_us: u64| Fault {
        kind,
        from_us,
        to_us: from_us + 200_000,
    };
    let (sim, modes) = hil_run(
        go,
        |s| {
            s.inject(press(FaultKind::EngagePress, 1_000_000));
            s.inject(press(FaultKind::CancelPress, 2_000_000));
        },
        3.0,
        false,
    );
    // Nobody else asks: disengaged until the press, engaged from the tick
    // after the press's first frame (DRIVER_OVERRIDES every 20 ms), then
    // disengaged by the cancel press, with its reason.
    let mode_at = |t: u64| modes.iter().rev().find(|m| m.0 <= t).unwrap().1;
    assert!(
        modes
            .iter()
            .filter(|m| m.0 < 1_000_000)
            .all(|m| m.1 == Mode::Disengaged)
    );
    assert_eq!(mode_at(1_100_000), Mode::Engaged);
    assert_eq!(mode_at(1_900_000), Mode::Engaged);
    assert_eq!(mode_at(2_100_000), Mode::Disengaged);
    let on = sim.view.first_engaged_us.unwrap();
    let off = sim.view.first_disengaged_after_engaged_us.unwrap();
    assert!((1_000_000..1_100_000).contains(&on), "{on}");
    assert!((2_000_000..2_100_000).contains(&off), "{off}");
    assert_eq!(sim.view.bad_checksums + sim.view.counter_errors, 0);
    // Without a press it never engages.
    let (sim, modes) = hil_run(go, |_| {}, 1.5, false);
    assert!(modes.iter().all(|m| m.1 == Mode::Disengaged));
    assert_eq!(sim.view.first_engaged_us, None);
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

#[test]
fn the_simulator_refuses_bad_flags_and_missing_interfaces() {
    for (args, want) in [
        (vec!["--drop", "spd:1-2"], "unknown message \"spd\""),
        (vec!["--silence", "2"], "expected FROM-TO"),
        (vec!["--nav", "1:9"], "the code must be 2-5"),
        (vec!["--flood", "x:1-2"], "is not a count"),
        (vec![], "CAN interface nosuchcan3"),
    ] {
        let out = support::statedrive()
            .args(["sim", "--can", "nosuchcan3", "--duration", "0.1"])
            .args(&args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(want),
            "{args:?}: {err}"
        );
    }
}
