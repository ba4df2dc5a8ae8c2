//! Bad episodes for `statedrive replay`: values the recording cannot hold
//! (a fractional `directions` once read as follow lane, a speed beyond f32
//! once sent as 0 m/s), and a replay that fails half way, which must leave
//! an earlier run's folder as it was.

use std::path::{Path, PathBuf};

use std::time::Duration;

use crate::support::{self, bundle, scratch};

fn replay(episode: &Path, out: &Path) -> (Option<i32>, String) {
    let (status, _, err) = support::run_with_limit(
        support::statedrive()
            .args(["replay", "--bundle"])
            .arg(bundle())
            .arg("--episode")
            .arg(episode)
            .arg("--out")
            .arg(out),
        Duration::from_secs(300),
    );
    (status.and_then(|s| s.code()), err)
}

fn episode_copy(name: &str) -> PathBuf {
    let dir = scratch().join(name);
    support::copy_dir(support::episode(), &dir);
    dir
}

fn edit_measurement(dir: &Path, frame: usize, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join(format!("measurements_{frame:05}.json"));
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(p, serde_json::to_string(&v).unwrap()).unwrap();
}

#[test]
fn values_out_of_their_range_are_refused_before_the_loop() {
    for (name, edit, want) in [
        (
            "directions-half",
            Box::new(|v: &mut serde_json::Value| v["directions"] = 0.5.into())
                as Box<dyn FnOnce(&mut serde_json::Value)>,
            "field 'directions' is 0.5, expected 2-5 (or 0)",
        ),
        (
            "directions-2.5",
            Box::new(|v: &mut serde_json::Value| v["directions"] = 2.5.into()),
            "field 'directions' is 2.5",
        ),
        (
            "speed-huge",
            Box::new(|v: &mut serde_json::Value| {
                v["playerMeasurements"]["forwardSpeed"] = 1e39.into()
            }),
            "field 'forwardSpeed' is 1e39, outside [-100, 100]",
        ),
        (
            "steer-far",
            Box::new(|v: &mut serde_json::Value| v["steer"] = 3.0.into()),
            "field 'steer' is 3.0, outside [-1, 1]",
        ),
    ] {
        let dir = episode_copy(name);
        edit_measurement(&dir, 7, edit);
        let out = scratch().join(format!("{name}-out"));
        let (code, err) = replay(&dir, &out);
        assert_eq!(code, Some(1), "{name}: {err}");
        assert!(err.contains("measurements_00007.json"), "{name}: {err}");
        assert!(err.contains(want), "{name}: {want:?} not in {err}");
        assert!(!out.exists(), "{name}: an output folder was left");
    }
}

#[test]
fn episodes_the_exporter_refuses_are_refused_here_too() {
    // A metadata file that is not an object once read as fps 10.
    let dir = episode_copy("meta-array");
    std::fs::write(dir.join("metadata.json"), "[]").unwrap();
    let (code, err) = replay(&dir, &scratch().join("meta-array-out"));
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("metadata.json: the top level is not an object"),
        "{err}"
    );
    // CARLA's speed factors are checked as the exporter checks them.
    let dir = episode_copy("stop-7");
    edit_measurement(&dir, 3, |v| v["stop_vehicle"] = 7.0.into());
    let (code, err) = replay(&dir, &scratch().join("stop-7-out"));
    assert_eq!(code, Some(1), "{err}");
    assert!(
        err.contains("field 'stop_vehicle' is 7.0, outside [0, 1]"),
        "{err}"
    );
    // A name with a sign is not a frame number.
    let dir = episode_copy("signed-name");
    std::fs::copy(
        dir.join("CentralRGB_00000.png"),
        dir.join("CentralRGB_+0099.png"),
    )
    .unwrap();
    let out = scratch().join("signed-name-out");
    let (code, err) = replay(&dir, &out);
    assert_eq!(code, Some(0), "{err}");
    let summary = std::fs::read_to_string(out.join("summary.txt")).unwrap();
    assert!(summary.contains("(40 frames at"), "{summary}");
}

#[test]
fn an_out_folder_holding_anything_else_is_never_replaced() {
    // --out mistyped as the episode: refused, the episode intact.
    let dir = episode_copy("out-is-episode");
    let before = std::fs::read_dir(&dir).unwrap().count();
    let (code, err) = replay(&dir, &dir);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("which this command does not write"), "{err}");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), before);
}

#[test]
fn timeouts_the_dbc_stretches_beyond_the_guards_bound_are_refused() {
    // A 10 s speed cycle: 10 periods would leave the guard driving on a
    // frozen speed for 100 s.
    let dbc = scratch().join("slow-speed.dbc");
    let text = statedrive_can::STATEDRIVE_DBC.replace(
        "BA_ \"GenMsgCycleTime\" BO_ 416 10;",
        "BA_ \"GenMsgCycleTime\" BO_ 416 10000;",
    );
    assert_ne!(text, statedrive_can::STATEDRIVE_DBC);
    std::fs::write(&dbc, text).unwrap();
    let mapping = scratch().join("slow-speed.toml");
    std::fs::write(&mapping, statedrive_can::STATEDRIVE_MAPPING).unwrap();
    let (status, _, err) = support::run_with_limit(
        support::statedrive()
            .args(["replay", "--bundle"])
            .arg(bundle())
            .arg("--episode")
            .arg(support::episode())
            .arg("--out")
            .arg(scratch().join("slow-speed-out"))
            .arg("--dbc")
            .arg(&dbc)
            .arg("--mapping")
            .arg(&mapping),
        Duration::from_secs(120),
    );
    assert_eq!(status.and_then(|s| s.code()), Some(1), "{err}");
    assert!(
        err.contains("speed: a timeout of 100000 ms (timeouts.stale_periods 10 x the 10000 ms cycle time of VEHICLE_SPEED)"),
        "{err}"
    );
}

#[test]
fn a_replay_that_fails_half_way_leaves_the_earlier_run_alone() {
    let out = scratch().join("keep-out");
    let (code, err) = replay(support::episode(), &out);
    assert_eq!(code, Some(0), "{err}");
    let before: Vec<(String, Vec<u8>)> = ["can.log", "telemetry.jsonl", "summary.txt"]
        .iter()
        .map(|n| (n.to_string(), std::fs::read(out.join(n)).unwrap()))
        .collect();
    // Frame 30 of 40 is not a PNG: found only when the loop reaches it.
    let dir = episode_copy("broken-frame");
    std::fs::write(dir.join("CentralRGB_00030.png"), b"not a png").unwrap();
    let (code, err) = replay(&dir, &out);
    assert_eq!(code, Some(1), "{err}");
    assert!(err.contains("CentralRGB_00030.png"), "{err}");
    for (name, bytes) in &before {
        assert_eq!(
            &std::fs::read(out.join(name)).unwrap(),
            bytes,
            "{name} changed"
        );
    }
    let left: Vec<_> = std::fs::read_dir(scratch())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".keep-out"))
        .collect();
    assert!(left.is_empty(), "temporary folders left: {left:?}");
}
