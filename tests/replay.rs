//! `statedrive replay` end to end: the golden CAN log (same bundle and
//! episode give a byte-identical log; `STATEDRIVE_UPDATE_GOLDEN=1` rewrites
//! the reference), the outputs it writes, and its errors before the loop.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use support::{export, scratch};

const GOLDEN: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../tests/golden/replay_can.log"
);

/// The golden inputs: a seed-0 bundle and a 40-frame seed-0 episode.
fn inputs() -> &'static (PathBuf, PathBuf) {
    static DIRS: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    DIRS.get_or_init(|| {
        let bundle = scratch().join("golden-bundle");
        let episode = scratch().join("golden-episode");
        export(&["init", "--seed", "0", "--out", bundle.to_str().unwrap()]);
        export(&[
            "synth",
            "--out",
            episode.to_str().unwrap(),
            "--frames",
            "40",
            "--seed",
            "0",
        ]);
        (bundle, episode)
    })
}

fn replay(bundle: &Path, episode: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    support::statedrive()
        .arg("replay")
        .arg("--bundle")
        .arg(bundle)
        .arg("--episode")
        .arg(episode)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .unwrap()
}

#[test]
fn replay_matches_the_golden_can_log() {
    let (bundle, episode) = inputs();
    let a = scratch().join("replay-a");
    let b = scratch().join("replay-b");
    for out in [&a, &b] {
        let r = replay(bundle, episode, out, &[]);
        assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    }
    let log_a = std::fs::read_to_string(a.join("can.log")).unwrap();
    let log_b = std::fs::read_to_string(b.join("can.log")).unwrap();
    assert_eq!(log_a, log_b, "two runs gave different CAN logs");
    if std::env::var_os("STATEDRIVE_UPDATE_GOLDEN").is_some() {
        std::fs::write(GOLDEN, &log_a).unwrap();
        println!("updated {GOLDEN}");
        return;
    }
    let golden = std::fs::read_to_string(GOLDEN)
        .expect("tests/golden/replay_can.log missing: run with STATEDRIVE_UPDATE_GOLDEN=1 once");
    if log_a != golden {
        let first = log_a
            .lines()
            .zip(golden.lines())
            .position(|(x, y)| x != y)
            .unwrap_or(log_a.lines().count().min(golden.lines().count()));
        panic!(
            "CAN log differs from {GOLDEN} at line {}: got {:?}, expected {:?} \
             (if the change is intended, rerun with STATEDRIVE_UPDATE_GOLDEN=1)",
            first + 1,
            log_a.lines().nth(first),
            golden.lines().nth(first)
        );
    }
}

#[test]
fn replay_writes_a_log_every_line_of_which_decodes() {
    let (bundle, episode) = inputs();
    let out = scratch().join("replay-c");
    let r = replay(bundle, episode, &out, &[]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let summary = String::from_utf8_lossy(&r.stdout);
    for key in [
        "ticks",
        "tick latency p50 / p99",
        "deadline misses",
        "guard intervention",
        "inertia events",
        "offline MAE",
    ] {
        assert!(summary.contains(key), "summary lacks {key}:\n{summary}");
    }
    assert!(summary.contains("disengaged -> engaged"), "{summary}");
    let telemetry = std::fs::read_to_string(out.join("telemetry.jsonl")).unwrap();
    assert_eq!(telemetry.lines().count(), 40);
    let db = statedrive_can::database::Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
    let log = std::fs::read_to_string(out.join("can.log")).unwrap();
    let mut drive = 0;
    let mut times: std::collections::BTreeMap<&str, Vec<u64>> = Default::default();
    let mut previous = 0;
    for line in log.lines() {
        let f = statedrive_can::candump::parse_line(line).unwrap();
        assert!(f.timestamp_us() >= previous, "out of time order: {line}");
        previous = f.timestamp_us();
        let (_, m) = db
            .by_id(f.id, f.extended)
            .expect("every frame is in the DBC");
        let cs = m.signals[m.checksum.unwrap()].raw(f.payload()) as u16;
        assert_eq!(
            statedrive_can::e2e::checksum(
                m,
                &statedrive_can::e2e::Protection::default_for(m),
                f.payload()
            ),
            Some(cs),
            "{line}"
        );
        times
            .entry(m.name.as_str())
            .or_default()
            .push(f.timestamp_us());
        if m.name == "DRIVE_COMMAND" {
            drive += 1;
            let mut v = [None; 9];
            m.decode(f.payload(), &mut v).unwrap();
            let get = |n: &str| v[m.signal_index(n).unwrap()].unwrap();
            assert!(get("STEER").abs() <= 1.0 && (0.0..=1.0).contains(&get("THROTTLE")));
            assert!(!(get("THROTTLE") > 0.05 && get("BRAKE") > 0.05), "{line}");
            if get("ENGAGED") == 0.0 {
                assert_eq!(get("THROTTLE"), 0.0, "throttle while not engaged: {line}");
            }
        }
    }
    // The vehicle's schedule on the episode's clock, whatever the camera
    // rate: 40 frames at 10 fps cover 4 s; DRIVE_COMMAND every 50 ms and
    // RUNTIME_STATUS every 100 ms (the DBC's cycle times), both from 0.
    let period = |name: &str| db.by_name(name).unwrap().1.period_us();
    for name in ["DRIVE_COMMAND", "RUNTIME_STATUS"] {
        let t = &times[name];
        assert!(
            t.windows(2).all(|w| w[1] - w[0] == period(name)),
            "{name}: {t:?}"
        );
        assert_eq!(t.len() as u64, 4_000_000 / period(name), "{name}");
    }
    assert_eq!(drive, 80);
    // And the vehicle's messages on theirs.
    for name in ["VEHICLE_SPEED", "DRIVER_OVERRIDES", "NAV_COMMAND"] {
        assert_eq!(times[name].len() as u64, 4_000_000 / period(name), "{name}");
    }
}

#[test]
fn bad_inputs_are_refused_before_the_loop() {
    let (bundle, episode) = inputs();
    // A malformed episode: a non-numeric field.
    let bad_ep = scratch().join("bad-episode");
    support::copy_dir(episode, &bad_ep);
    let m = bad_ep.join("measurements_00007.json");
    let text = std::fs::read_to_string(&m)
        .unwrap()
        .replace("\"throttle\":", "\"throttle\": \"x\", \"_t\":");
    std::fs::write(&m, text).unwrap();
    let r = replay(bundle, &bad_ep, &scratch().join("o1"), &[]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(
        !r.status.success() && err.contains("measurements_00007.json") && err.contains("throttle"),
        "{err}"
    );
    // A missing bundle part.
    let bad_b = scratch().join("bad-bundle");
    support::copy_dir(bundle, &bad_b);
    std::fs::remove_file(bad_b.join("right/stage2.onnx")).unwrap();
    let r = replay(&bad_b, episode, &scratch().join("o2"), &[]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(
        !r.status.success() && err.contains("right/stage2.onnx"),
        "{err}"
    );
    // A config value out of range.
    let cfg = scratch().join("bad.toml");
    std::fs::write(&cfg, "[limits]\nthrottle_max = 2.0\n").unwrap();
    let r = replay(
        bundle,
        episode,
        &scratch().join("o3"),
        &["--config", cfg.to_str().unwrap()],
    );
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(
        !r.status.success() && err.contains("limits.throttle_max"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn explain_draws_every_nth_policy_tick_without_changing_the_can_log() {
    let (bundle, episode) = inputs();
    let out = scratch().join("replay-explain");
    let pics = scratch().join("replay-explain-pictures");
    let r = replay(
        bundle,
        episode,
        &out,
        &["--explain", pics.to_str().unwrap(), "--every", "8"],
    );
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    // The bus is the golden one: drawing happens beside the loop, not in it.
    assert_eq!(
        std::fs::read_to_string(out.join("can.log")).unwrap(),
        std::fs::read_to_string(GOLDEN).unwrap()
    );
    let mut names: Vec<String> = std::fs::read_dir(&pics)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    names.sort();
    // 40 frames: the policy runs from the first tick on, one in 8 is drawn.
    assert!((5..=6).contains(&names.len()), "{names:?}");
    assert_eq!(names[0], "explain_00000.png");
    let frame = image::open(episode.join("CentralRGB_00000.png")).unwrap();
    let pic = image::open(pics.join(&names[1])).unwrap();
    assert_eq!(
        (pic.width(), pic.height()),
        (2 * frame.width(), frame.height())
    );
    // Inside --out, or --out itself: refused before any work.
    for inside in [out.join("pictures"), out.clone()] {
        let r = replay(
            bundle,
            episode,
            &out,
            &["--explain", inside.to_str().unwrap()],
        );
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(
            !r.status.success() && err.contains("apart from --out"),
            "{err}"
        );
    }
    assert!(out.join("can.log").exists(), "the earlier --out stays");
    // A folder holding anything else is refused, and left as it was.
    let foreign = scratch().join("replay-explain-foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let r = replay(
        bundle,
        episode,
        &scratch().join("replay-explain-2"),
        &["--explain", foreign.to_str().unwrap()],
    );
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("notes.txt"), "{err}");
    assert_eq!(
        std::fs::read_to_string(foreign.join("notes.txt")).unwrap(),
        "mine"
    );
}
