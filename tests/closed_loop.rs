//! `statedrive world benchmark` end to end: a bundle drives a route of the
//! suite through the runtime in lockstep, byte for byte the same twice (the
//! CAN log, the trace, the score); oracles score as they must through the
//! binary; shards and reruns merge by their episode files into the tables;
//! bad flags and bad bundles are refused with one error line naming them.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use std::path::Path;

use support::statedrive;

fn benchmark(out: &Path, args: &[&str]) -> std::process::Output {
    statedrive()
        .args(["world", "benchmark", "--out"])
        .arg(out)
        .args(args)
        .output()
        .unwrap()
}

fn ok(out: &Path, args: &[&str]) -> String {
    let o = benchmark(out, args);
    assert!(
        o.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

fn score(path: &Path) -> serde_json::Value {
    let mut v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(path.join("score.json")).unwrap()).unwrap();
    // Wall time is the machine's, not the episode's.
    let o = v.as_object_mut().unwrap();
    o.remove("wall_s");
    o.remove("ticks_per_wall_s");
    v
}

#[test]
fn a_bundle_drives_a_route_the_same_byte_for_byte_twice() {
    let bundle = support::bundle().to_str().unwrap();
    let args = [
        "--bundle",
        bundle,
        "--name",
        "m",
        "--only",
        "training-regular-r00",
        "--time-limit",
        "15",
    ];
    let (a, b) = (
        support::scratch().join("twice-a"),
        support::scratch().join("twice-b"),
    );
    ok(&a, &args);
    ok(&b, &args);
    let ep = "m/training-regular-r00-w1";
    for f in ["can.log", "trace.jsonl", "sheet.png", "explain.png"] {
        let (x, y) = (
            std::fs::read(a.join(ep).join(f)).unwrap(),
            std::fs::read(b.join(ep).join(f)).unwrap(),
        );
        assert!(x == y, "{f} differs between two runs");
        assert!(!x.is_empty(), "{f} is empty");
    }
    let s = score(&a.join(ep));
    assert_eq!(s, score(&b.join(ep)));
    let sc = &s["score"];
    assert_eq!(sc["timeout_s"], 15.0, "{s}");
    // Until it ended (the random model leaves the road): a tick per camera
    // frame at 10 Hz, a drive command every 50 ms.
    let t = sc["time_s"].as_f64().unwrap();
    assert!(t > 1.0 && t <= 15.01, "{s}");
    let ticks = sc["ticks"].as_u64().unwrap() as f64;
    assert!((ticks - t * 10.0).abs() <= 2.0, "{s}");
    let drive = sc["drive_frames"].as_u64().unwrap() as f64;
    assert!((drive - t * 20.0).abs() <= 3.0, "{s}");
    assert_eq!(sc["bad_runtime_frames"], 0, "{s}");
    assert_eq!(sc["rx_rejects"], 0, "{s}");
    let log = std::fs::read_to_string(a.join(ep).join("can.log")).unwrap();
    // Speed every 10 ms, overrides every 20, nav every 100, drive every 50,
    // status every 100: all on the bus, both ways.
    for (id, per_s) in [
        ("1A0", 100.0),
        ("1A4", 50.0),
        ("1B0", 10.0),
        ("200", 20.0),
        ("210", 10.0),
    ] {
        let n = log
            .lines()
            .filter(|l| l.contains(&format!(" world0 {id}#")))
            .count() as f64;
        assert!((n - t * per_s).abs() <= 3.0, "{id}: {n} frames in {t} s");
    }
    // The explanations: 8 tiles, stage 1 beside stage 2, 2 a row.
    let explain = image::open(a.join(ep).join("explain.png")).unwrap();
    assert_eq!((explain.width(), explain.height()), (1600, 1200));
    let trace = std::fs::read_to_string(a.join(ep).join("trace.jsonl")).unwrap();
    assert_eq!(trace.lines().count() as f64, ticks);
    let first: serde_json::Value = serde_json::from_str(trace.lines().nth(20).unwrap()).unwrap();
    assert!(
        first["raw"].is_array() && first["stop"].is_array(),
        "{first}"
    );
}

#[test]
fn oracles_score_through_the_binary_and_shards_merge_into_the_tables() {
    let out = support::scratch().join("oracles");
    // The kerb oracle leaves the road within seconds on every route.
    let whole = support::scratch().join("oracles-whole");
    ok(&whole, &["--oracle", "kerb", "--only", "training-empty"]);
    ok(
        &out,
        &[
            "--oracle",
            "kerb",
            "--only",
            "training-empty",
            "--shard",
            "0/2",
        ],
    );
    let report = ok(
        &out,
        &[
            "--oracle",
            "kerb",
            "--only",
            "training-empty",
            "--shard",
            "1/2",
        ],
    );
    for r in 0..3 {
        let ep = format!("kerb/training-empty-r{r:02}-w{}", [1, 3, 6][r]);
        let s = score(&out.join(&ep));
        assert_eq!(s, score(&whole.join(&ep)), "{ep}: shards and one run agree");
        // An oracle has no attention maps to draw.
        assert!(!out.join(&ep).join("explain.png").exists(), "{ep}");
        assert_eq!(s["score"]["outcome"], "collision", "{s}");
        assert!(
            s["score"]["sidewalk_invasions"].as_u64().unwrap() >= 1,
            "{s}"
        );
    }
    assert!(
        report.contains("| kerb | Training conditions | 0 (3) | – (0) | – (0) |"),
        "{report}"
    );
    // A rerun drives nothing again.
    let o = benchmark(&out, &["--oracle", "kerb", "--only", "training-empty"]);
    assert!(o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("0 episode(s) driven"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    // An episode still being written (a hidden sibling) is not counted.
    let hidden = out.join("kerb/.training-empty-r00-w1.partial");
    std::fs::create_dir_all(&hidden).unwrap();
    std::fs::copy(
        out.join("kerb/training-empty-r00-w1/score.json"),
        hidden.join("score.json"),
    )
    .unwrap();
    let o = statedrive()
        .args(["world", "report", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stdout)
            .contains("| kerb | Training conditions | 0 (3) | – (0) | – (0) |"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    // A car that never moves times out, and its inertia is counted.
    let report = ok(
        &out,
        &[
            "--oracle",
            "still",
            "--only",
            "training-empty-r00",
            "--time-limit",
            "12",
        ],
    );
    let s = score(&out.join("still/training-empty-r00-w1"));
    assert_eq!(s["score"]["outcome"], "timeout", "{s}");
    assert_eq!(s["score"]["inertia"], true, "{s}");
    assert!(
        report.contains("| still | empty | 1 | 0 | 0 | 0 | 0 | 1 | 1 |"),
        "{report}"
    );
    assert!(
        report.contains("| kerb | empty | 3 | 0 | 0 | 0 | 3 |"),
        "{report}"
    );
    let md = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(md.ends_with(&report), "report.md holds the tables printed");
}

fn refused(args: &[&str], says: &str) {
    let out = support::scratch().join("refused");
    let o = benchmark(&out, args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{args:?} was accepted");
    assert!(err.contains(says), "{args:?}: {err}");
}

#[test]
fn bad_flags_and_bad_bundles_are_refused_naming_them() {
    refused(&["--oracle", "nope"], "`nope` is not an oracle");
    refused(&["--suite", "carla"], "`carla` is not a suite");
    refused(&[], "--bundle");
    refused(
        &["--oracle", "still", "--bundle", "x"],
        "cannot be used with",
    );
    refused(
        &["--oracle", "still", "--only", "no-such-episode"],
        "no episode of nocrash-small matches --only no-such-episode",
    );
    refused(
        &["--oracle", "still", "--name", "a/b"],
        "`a/b`: `/` is not allowed",
    );
    refused(&["--oracle", "still", "--time-limit", "0"], "--time-limit");
    let missing = support::scratch().join("no-bundle-here");
    refused(&["--bundle", missing.to_str().unwrap()], "no-bundle-here");
    // A bundle with a tampered file is refused before any episode.
    let bad = support::copy_bundle("closed-loop-tampered");
    let f = bad.join("backbone.onnx");
    let mut bytes = std::fs::read(&f).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0xff;
    std::fs::write(&f, bytes).unwrap();
    refused(&["--bundle", bad.to_str().unwrap()], "backbone.onnx");
    let o = statedrive()
        .args(["world", "report", "--out"])
        .arg(support::scratch().join("empty-report"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("empty-report"));
}

#[test]
fn a_recorded_episode_is_complete_only_with_its_data() {
    let out = support::scratch().join("recorded");
    let _ = std::fs::remove_dir_all(&out);
    let args = [
        "--oracle",
        "kerb",
        "--only",
        "training-empty-r00",
        "--time-limit",
        "4",
        "--record-data",
    ];
    ok(&out, &args);
    let data = out.join("kerb/training-empty-r00-w1/carla100");
    let frames = std::fs::read_dir(&data)
        .unwrap()
        .filter(|e| {
            let name = e.as_ref().unwrap().file_name();
            name.to_string_lossy().starts_with("measurements_")
        })
        .count();
    let meta: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("metadata.json")).unwrap()).unwrap();
    assert_eq!(meta["frames"], frames, "{meta}");
    assert!(frames > 10, "{frames} frames in 4 s at 10 Hz");
    for f in ["CentralRGB_00000.png", "SegCentral_00000.png"] {
        assert!(data.join(f).is_file(), "{f}");
    }
    // Its data lost, the episode is driven again, byte for byte as before.
    let before = std::fs::read(data.join("measurements_00010.json")).unwrap();
    std::fs::remove_file(data.join("metadata.json")).unwrap();
    let o = benchmark(&out, &args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("not complete") && err.contains("carla100/metadata.json: missing"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(data.join("measurements_00010.json")).unwrap(),
        before
    );
    // Recording is part of the run's key: unrecorded into the same folder
    // is refused, naming the flag.
    let o = benchmark(&out, &args[..6]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("--record-data recorded; this run's is not recorded"),
        "{err}"
    );
}
