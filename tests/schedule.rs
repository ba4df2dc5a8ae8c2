//! The runtime's schedule on a manual clock (the rules are in
//! `runtime/src/runtime.rs`): the drive command every 50 ms and the status
//! every 100 ms whatever the camera rate; a stale frame ticked again; a
//! camera that stops; a frame received between two ticks; the warm-up flag;
//! a deadline overrun; a late poll.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use statedrive::Runtime;
use statedrive::control::clock::ManualClock;
use statedrive::control::config::VehicleConfig;
use statedrive::control::guard::{Faults, Mode};
use statedrive::model::policy::{PolicyInput, PolicyOutput, ScriptedPolicy};
use statedrive_can::e2e;
use support::lockstep::{CAMERA, Event, Lockstep, interface};

type Script = fn(&PolicyInput<'_>) -> PolicyOutput;

fn go(_: &PolicyInput<'_>) -> PolicyOutput {
    PolicyOutput {
        throttle: 0.4,
        ..PolicyOutput::default()
    }
}

fn rig(camera_us: u64) -> Lockstep<ScriptedPolicy<Script>> {
    Lockstep::new(ScriptedPolicy::new(go as Script), camera_us)
}

const DRIVE_ID: u32 = 0x200;
const STATUS_ID: u32 = 0x210;

/// Times (µs) of the frames with `id` the runtime sent up to `until`.
fn sent(r: &mut Lockstep<ScriptedPolicy<Script>>, until: u64) -> (Vec<u64>, Vec<u64>, u64) {
    let (mut drive, mut status, mut ticks) = (Vec::new(), Vec::new(), 0);
    let (db, _) = interface();
    r.run_until(until, |t, e| {
        if let Event::Poll(p) = e {
            ticks += u64::from(p.tick.is_some());
            for f in &p.tx {
                let (_, m) = db.by_id(f.id, f.extended).unwrap();
                assert_eq!(
                    e2e::checksum_ok(
                        m,
                        &statedrive_can::e2e::Protection::default_for(m),
                        f.payload()
                    ),
                    Some(true)
                );
                match f.id {
                    DRIVE_ID => drive.push(t),
                    STATUS_ID => status.push(t),
                    other => panic!("sent {other:#x}"),
                }
            }
        }
    });
    (drive, status, ticks)
}

fn spacing(times: &[u64]) -> Vec<u64> {
    times.windows(2).map(|w| w[1] - w[0]).collect()
}

#[test]
fn drive_every_50_ms_and_status_every_100_ms_whatever_the_camera_rate() {
    // 30, 20, 10, 7 and 5 frames a second.
    for camera_us in [33_333, 50_000, 100_000, 142_857, 200_000] {
        let mut r = rig(camera_us);
        r.engage = true;
        let (drive, status, ticks) = sent(&mut r, 3_000_000);
        assert!(
            spacing(&drive).iter().all(|&d| d == 50_000),
            "camera {camera_us} µs: drive spacing {:?}",
            spacing(&drive)
        );
        assert!(
            spacing(&status).iter().all(|&d| d == 100_000),
            "camera {camera_us} µs: status spacing {:?}",
            spacing(&status)
        );
        // From the first tick (at 0) and the first poll (at 0) to 3 s.
        assert_eq!((drive.len(), status.len()), (61, 31), "camera {camera_us}");
        assert_eq!(ticks, 3_000_000 / camera_us + 1, "one tick per frame");
        assert_eq!(r.rt.mode(), Mode::Engaged, "camera {camera_us}");
        let st = r.rt.tx_stats();
        assert_eq!(st.skipped_slots, 0);
        assert_eq!(
            (st.drive_frames, st.status_frames),
            (drive.len() as u64, status.len() as u64)
        );
    }
}

#[test]
fn nothing_ticks_before_the_first_camera_frame_but_the_heartbeat_goes_out() {
    let mut r = rig(50_000);
    r.camera(None, 0);
    let (drive, status, ticks) = sent(&mut r, 1_000_000);
    assert_eq!(ticks, 0);
    assert!(drive.is_empty(), "no command before the first tick");
    assert_eq!(status.len(), 11, "status at 0, 100, …, 1000 ms");
    // The first frame: a tick at once, and the drive command from then on.
    r.camera(Some(50_000), 1_020_000);
    let (drive, _, ticks) = sent(&mut r, 1_200_000);
    assert_eq!(ticks, 4, "1020, 1070, 1120, 1170 ms");
    assert_eq!(drive, [1_020_000, 1_070_000, 1_120_000, 1_170_000]);
}

#[test]
fn a_camera_that_stops_is_ticked_again_once_stale_and_the_commands_keep_their_schedule() {
    let mut r = rig(50_000);
    r.engage = true;
    r.run_until(1_000_000, |_, _| {});
    assert_eq!(r.rt.mode(), Mode::Engaged);
    // The last frame at 1.000 s; the camera timeout is 250 ms.
    r.camera(None, 0);
    let mut ticks = Vec::new();
    let mut drive = Vec::new();
    r.run_until(2_000_000, |t, e| {
        if let Event::Poll(p) = e {
            if let Some(out) = p.tick {
                ticks.push((t, out.guard.mode, out.health));
            }
            if p.tx.iter().any(|f| f.id == DRIVE_ID) {
                drive.push(t);
            }
        }
    });
    // No tick until the frame is stale, then one at once and every drive
    // period, each seeing the stale camera.
    assert_eq!(ticks[0].0, 1_250_001, "{ticks:?}");
    assert!(ticks.iter().all(|t| t.2.contains(Faults::CAMERA_STALE)));
    assert_eq!(ticks[0].1, Mode::SoftDisable);
    assert!(
        spacing(&ticks.iter().map(|t| t.0).collect::<Vec<_>>())
            .iter()
            .all(|&d| d == 50_000)
    );
    assert_eq!(ticks.len(), 15, "1250.001 ms to 1950.001 ms");
    assert!(spacing(&drive).iter().all(|&d| d == 50_000), "{drive:?}");
    assert_eq!(drive.len(), 20, "1.05 s to 2.0 s");
    // The camera returns: ticks on its frames again.
    r.camera(Some(50_000), 2_010_000);
    let mut back = Vec::new();
    r.run_until(2_200_000, |t, e| {
        if let Event::Poll(p) = e
            && let Some(out) = p.tick
        {
            back.push((t, out.health.contains(Faults::CAMERA_STALE)));
        }
    });
    assert_eq!(
        back,
        [
            (2_000_001, true),
            (2_010_000, false),
            (2_060_000, false),
            (2_110_000, false),
            (2_160_000, false)
        ]
    );
}

#[test]
fn a_frame_received_between_two_ticks_is_used_by_the_next_tick_and_ticks_nothing() {
    let mut r = rig(50_000);
    r.engage = true;
    r.run_until(500_000, |_, _| {});
    let before = r.tick(false);
    assert!((before.state.speed - 5.0).abs() < 0.01);
    // From here the vehicle sends nothing but one speed frame, 25 ms after
    // the tick.
    r.silent = true;
    let t = r.now();
    let speed = r.vehicle.mapping().speed.message;
    r.signals.speed = 8.0;
    let f = r.vehicle.frame_now(speed, &r.signals).unwrap();
    r.rt.receive(&f, t + 25_000).unwrap();
    let mut between = 0;
    r.run_until(t + 49_999, |_, e| {
        if let Event::Poll(p) = e {
            between += u64::from(p.tick.is_some());
        }
    });
    assert_eq!(between, 0, "a received frame does not tick");
    let next = r.tick(false);
    assert_eq!(r.now(), t + 50_000);
    assert!((next.state.speed - 8.0).abs() < 0.01, "{:?}", next.state);
    assert_eq!(next.guard.mode, Mode::Engaged, "the speed frame is fresh");
}

#[test]
fn the_warm_up_is_flagged_once() {
    let mut r = rig(50_000);
    let mut flags = Vec::new();
    r.run_until(1_000_000, |_, e| {
        if let Event::Poll(p) = e
            && p.tick.is_some()
        {
            flags.push(p.warmed_up);
        }
    });
    let warmup = VehicleConfig::default().guard.warmup_ticks as usize;
    assert_eq!(flags.iter().filter(|f| **f).count(), 1);
    assert!(flags[warmup - 1], "flagged on tick {warmup}: {flags:?}");
}

#[test]
fn a_tick_that_overruns_its_deadline_is_a_fault_on_the_next_tick() {
    let clock = ManualClock::at(0);
    // The policy takes 150 ms on the manual clock once, at 1 s.
    let slow = |_: &PolicyInput<'_>| {
        if statedrive::control::clock::now_us(&clock) == 1_000_000 {
            clock.advance(150_000);
        }
        PolicyOutput {
            throttle: 0.4,
            ..PolicyOutput::default()
        }
    };
    let (db, map) = interface();
    let mut rt = Runtime::new(
        ScriptedPolicy::new(slow),
        VehicleConfig::default(),
        db.clone(),
        map.clone(),
        CAMERA,
    );
    let mut vehicle = statedrive_can::vehicle::VehicleSender::new(db.clone(), map);
    let signals = statedrive_can::vehicle::VehicleSignals {
        speed: 5.0,
        ..Default::default()
    };
    let pixels = vec![0u8; CAMERA.0 * CAMERA.1 * 3];
    let mut results = Vec::new();
    for (k, t) in (0..=1_100_000u64).step_by(50_000).enumerate() {
        clock.set(t);
        let mut frames = Vec::new();
        while vehicle.next_due_us() <= t {
            let due = vehicle.next_due_us();
            vehicle.poll(due, &signals, |_| Default::default(), &mut |f| {
                frames.push((due, f))
            });
        }
        for (at, f) in frames {
            rt.receive(&f, at).unwrap();
        }
        rt.camera_frame(&pixels, k as u64, t).unwrap();
        rt.request_engage();
        let p = rt.poll(&clock);
        let tick = p.tick.unwrap();
        results.push((t, p.latency_us, tick.guard.mode, tick.health));
    }
    let slow_tick = results.iter().find(|r| r.0 == 1_000_000).unwrap();
    assert_eq!(slow_tick.1, 150_000, "the latency on the caller's clock");
    assert_eq!(rt.controller().deadline_misses, 1);
    let after = results.iter().find(|r| r.0 == 1_050_000).unwrap();
    assert!(after.3.contains(Faults::DEADLINE_OVERRUN), "{after:?}");
    assert_eq!(after.2, Mode::SoftDisable);
    let before = results.iter().find(|r| r.0 == 950_000).unwrap();
    assert_eq!(before.2, Mode::Engaged);
}

#[test]
fn a_late_poll_sends_each_message_once_and_keeps_the_grid() {
    let mut r = rig(1_000_000);
    r.run_until(0, |_, _| {});
    let (db, map) = interface();
    // Nothing polls between 0 and 260 ms (a stalled process).
    let clock = ManualClock::at(260_000);
    let p = r.rt.poll(&clock);
    let ids: Vec<u32> = p.tx.iter().map(|f| f.id).collect();
    assert_eq!(ids, [DRIVE_ID, STATUS_ID], "each once, not a burst");
    let st = r.rt.tx_stats();
    // The drive slot of 50 ms goes out late, at 260 ms, and those of 100 to
    // 250 ms are skipped (4); the status slot of 100 ms goes out, 200 is
    // skipped (1).
    assert_eq!(st.skipped_slots, 4 + 1);
    assert_eq!(r.rt.poll_at(), 300_000, "the next drive slot on the grid");
    let drive = &db.messages()[map.drive_message()];
    let counters: Vec<u8> = [&p.tx[0]]
        .iter()
        .map(|f| {
            e2e::counter(
                drive,
                &statedrive_can::e2e::Protection::default_for(drive),
                f.payload(),
            )
            .unwrap()
        })
        .collect();
    assert_eq!(counters, [1], "the counter steps by one per frame sent");
}
