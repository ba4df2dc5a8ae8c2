//! Criterion benches for each stage of the tick: preprocessing (800x600 →
//! 200x88), backbone, stage 1, stage 2, and the whole policy step, on one
//! bundle. The bundle is `$STATEDRIVE_BUNDLE`, or one made with
//! `$STATEDRIVE_EXPORT init --seed 0` (scripts/bench.sh sets both up).
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::hint::black_box;
use std::path::PathBuf;

use criterion::{Criterion, criterion_group, criterion_main};
use statedrive::model::contract::Command;
use statedrive::model::policy::{Policy, PolicyInput, PolicyOutput, VehicleState};
use statedrive::model::preprocess::Frame;
use statedrive::model::tract_policy::TractPolicy;

fn bundle_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("STATEDRIVE_BUNDLE") {
        return PathBuf::from(dir);
    }
    let exporter = std::env::var_os("STATEDRIVE_EXPORT")
        .expect("set STATEDRIVE_BUNDLE (a bundle) or STATEDRIVE_EXPORT (the exporter); see scripts/bench.sh");
    let dir = std::env::temp_dir().join(format!("statedrive-bench-{}", std::process::id()));
    let ok = std::process::Command::new(exporter)
        .args(["init", "--seed", "0", "--out"])
        .arg(&dir)
        .status()
        .expect("cannot run the exporter")
        .success();
    assert!(ok, "statedrive-export init failed");
    dir
}

fn frame_bytes(width: usize, height: usize) -> Vec<u8> {
    // A smooth gradient with some texture: representative of a road scene's cost.
    (0..width * height * 3)
        .map(|i| ((i / 3 % width) ^ (i / (3 * width))) as u8)
        .collect()
}

fn benches(c: &mut Criterion) {
    let dir = bundle_dir();
    let (w, h) = (800, 600);
    let rgb = frame_bytes(w, h);
    let frame = Frame {
        width: w,
        height: h,
        rgb: &rgb,
    };
    let (_, mut policy) = TractPolicy::load(&dir, w, h).expect("bundle");
    let state = VehicleState {
        speed: 5.0,
        steer: 0.0,
        throttle: 0.3,
        brake: 0.0,
    };
    let command = Command::FollowLane;
    let mut out = PolicyOutput::default();
    let input = PolicyInput {
        frame,
        state,
        command,
    };
    policy.step(&input, &mut out).expect("warm-up step");

    c.bench_function("preprocess_800x600", |b| {
        b.iter(|| policy.preprocess(black_box(frame)).unwrap())
    });
    c.bench_function("backbone", |b| b.iter(|| policy.run_backbone().unwrap()));
    c.bench_function("stage1", |b| {
        b.iter(|| {
            policy
                .run_stage1(command, black_box(state), &mut out)
                .unwrap()
        })
    });
    c.bench_function("stage2", |b| {
        b.iter(|| policy.run_stage2(command, &mut out).unwrap())
    });
    c.bench_function("policy_step", |b| {
        b.iter(|| policy.step(black_box(&input), &mut out).unwrap())
    });
    c.bench_function("ccm", |b| {
        b.iter(|| policy.next_speed(0.0, 0.3, 0.0, black_box(5.0)).unwrap())
    });
    if std::env::var_os("STATEDRIVE_BUNDLE").is_none() {
        let _ = std::fs::remove_dir_all(&dir);
    }
}

criterion_group!(policy, benches);
criterion_main!(policy);
