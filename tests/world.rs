//! `statedrive world` end to end: `collect` writes CARLA100 episodes that
//! the runtime's reader takes, the same episodes whether written by one
//! thread, by several, or by shards in separate processes (byte for byte),
//! and refuses bad flags with one error line; `show` writes its sheet.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use std::path::Path;

use support::statedrive;

fn collect(out: &Path, extra: &[&str]) -> serde_json::Value {
    let o = statedrive()
        .args([
            "world",
            "collect",
            "--town",
            "Town02",
            "--density",
            "regular",
            "--seed",
            "5",
        ])
        .args(["--episodes", "3", "--frames", "6", "--out"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap()
}

/// Every file under `dir`, by relative path, with its bytes.
fn tree(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        if e.file_type().unwrap().is_dir() {
            for (n, b) in tree(&e.path()) {
                out.push((format!("{name}/{n}"), b));
            }
        } else {
            out.push((name, std::fs::read(e.path()).unwrap()));
        }
    }
    out.sort();
    out
}

/// Run a Python snippet in the training side's environment with `arg` as
/// `sys.argv[1]`; its stdout.
fn python(code: &str, arg: &Path) -> String {
    let python =
        std::env::var("STATEDRIVE_PYTHON").expect("STATEDRIVE_PYTHON: run scripts/test.sh");
    let o = std::process::Command::new(python)
        .args(["-c", code])
        .arg(arg)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn collect_writes_the_same_episodes_on_one_thread_on_several_and_in_shards() {
    let tmp = tempfile::tempdir().unwrap();
    let one = tmp.path().join("one");
    let summary = collect(&one, &["--noise"]);
    assert_eq!(summary["episodes"], 3);
    assert_eq!(summary["frames"], 18);
    let jobs = tmp.path().join("jobs");
    collect(&jobs, &["--noise", "--jobs", "2"]);
    assert_eq!(tree(&one), tree(&jobs));
    let sharded = tmp.path().join("sharded");
    for s in ["0/2", "1/2"] {
        collect(&sharded, &["--noise", "--shard", s]);
    }
    assert_eq!(tree(&one), tree(&sharded));
    for k in 0..3 {
        let ep =
            statedrive::io::carla100::Episode::open(one.join(format!("episode_{k:05}"))).unwrap();
        assert_eq!(ep.frames.len(), 6);
    }
    // An episode already there is never overwritten.
    let o = statedrive()
        .args([
            "world",
            "collect",
            "--town",
            "Town02",
            "--episodes",
            "1",
            "--frames",
            "2",
            "--out",
        ])
        .arg(&one)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("episode_00000"),
        "the error names the episode: {err}"
    );
    assert_eq!(tree(&one), tree(&jobs), "and the episode is as it was");
}

#[test]
fn bad_flags_are_refused_with_one_line_naming_them() {
    for (args, want) in [
        (&["--town", "Town03"][..], "not a town"),
        (&["--weather", "2"][..], "not a weather"),
        (&["--density", "busy"][..], "not a density"),
        (&["--shard", "2/2"][..], "want 0 <= I < N"),
        (&["--format", "corl2017"][..], "corl2017"),
        (&["--episodes", "0"][..], "episodes"),
        (
            &["--noise", "--noise-share", "1.5"][..],
            "1.5\" is not a share from 0 to 1",
        ),
        (
            &["--noise", "--noise-share", "NaN"][..],
            "\"NaN\" is not a share from 0 to 1",
        ),
        (&["--noise-share", "0.5"][..], "--noise"),
    ] {
        let o = statedrive()
            .args(["world", "collect", "--out", "/nonexistent/never"])
            .args(args)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn show_writes_a_sheet_of_the_camera_its_segmentation_and_the_map() {
    let tmp = tempfile::tempdir().unwrap();
    let png = tmp.path().join("sheet.png");
    let o = statedrive()
        .args([
            "world",
            "show",
            "--town",
            "Town02",
            "--weather",
            "SoftRainSunset",
            "--seconds",
            "3",
            "--out",
        ])
        .arg(&png)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let img = image::open(&png).unwrap().to_rgb8();
    // Two 800 × 600 views side by side above a 0.5 m/pixel map of the
    // town and 40 m of grass around it (270 × 280 m).
    assert_eq!(img.dimensions(), (1600, 600 + 560));
    let o = statedrive()
        .args(["world", "show", "--out"])
        .arg(tmp.path().join("sheet.jpg"))
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("PNG"));
}

#[test]
fn corl2017_is_written_through_the_exporter_with_h5py_and_reads_back() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("h5");
    let o = std::process::Command::new(support::exporter())
        .env("STATEDRIVE_BIN", env!("CARGO_BIN_EXE_statedrive"))
        .args([
            "world",
            "collect",
            "--town",
            "Town01",
            "--density",
            "empty",
            "--seed",
            "3",
        ])
        .args([
            "--episodes",
            "2",
            "--frames",
            "120",
            "--format",
            "corl2017",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(summary["files"], 1);
    assert_eq!(summary["samples"], 200);
    assert_eq!(summary["left_over"], 40);
    // The training side's reader: shapes, types, and the expert's speed in
    // km/h in column 10.
    let text = python(
        "import sys; from statedrive_export.world import read_corl2017; \
             r, t = read_corl2017(sys.argv[1]); print(r.shape, r.dtype, t.shape, t.dtype, float(t[:, 10].max()))",
        &out.join("data_00000.h5"),
    );
    assert!(
        text.starts_with("(200, 88, 200, 3) uint8 (200, 28) float32"),
        "{text}"
    );
    let top: f64 = text.split_whitespace().last().unwrap().parse().unwrap();
    assert!(
        (20.0..40.0).contains(&top),
        "the expert's top speed, km/h: {top}"
    );
    assert!(!out.read_dir().unwrap().any(|e| {
        e.unwrap()
            .file_name()
            .to_string_lossy()
            .starts_with(".compact")
    }));
}

#[test]
fn a_world_episode_replays_through_the_runtime_and_reads_on_the_training_side() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    collect(&data, &["--lateral"]);
    let ep = data.join("episode_00001");
    let out = tmp.path().join("replay");
    let o = statedrive()
        .args(["replay", "--bundle"])
        .arg(support::bundle())
        .arg("--episode")
        .arg(&ep)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.join("can.log").is_file());
    let text = python(
        "import sys; from statedrive_export.episode import Episode; \
             e = Episode(sys.argv[1]); m = e.frames[-1].measurement; \
             print(len(e), e.fps, e.image(0).shape, m.command, m.stop)",
        &ep,
    );
    assert!(text.starts_with("6 10.0 (600, 800, 3) "), "{text}");
}

#[test]
fn survey_prints_one_line_per_town_and_density_and_the_expert_neither_collides_nor_runs_reds() {
    let o = statedrive()
        .args(["world", "survey", "--routes", "1", "--seed", "4", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let lines: Vec<serde_json::Value> = String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 6);
    for l in &lines {
        assert_eq!(l["routes"], 1, "{l}");
        for key in [
            "vehicle_collisions",
            "pedestrian_collisions",
            "other_collisions",
            "red_lights",
        ] {
            assert_eq!(l[key], 0, "{l}");
        }
    }
}

fn replay(episode: &Path, out: &Path) -> std::process::Output {
    statedrive()
        .args(["replay", "--bundle"])
        .arg(support::bundle())
        .arg("--episode")
        .arg(episode)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

/// The policy's raw steer per frame of a replay.
fn raw_steer(out: &Path) -> Vec<f64> {
    std::fs::read_to_string(out.join("telemetry.jsonl"))
        .unwrap()
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["raw"]["steer"].as_f64()
        })
        .collect()
}

#[test]
fn a_compact_episode_replays_as_its_full_frames_do_without_a_second_crop() {
    let tmp = tempfile::tempdir().unwrap();
    let (full, compact) = (tmp.path().join("full"), tmp.path().join("compact"));
    collect(&full, &[]);
    collect(&compact, &["--compact"]);
    let (a, b) = (
        tmp.path().join("replay-full"),
        tmp.path().join("replay-compact"),
    );
    for (ep, out) in [(&full, &a), (&compact, &b)] {
        let o = replay(&ep.join("episode_00000"), out);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    // The compact frames are the full ones through the same preprocessing,
    // rounded to bytes: the policy sees the same picture (a second crop
    // would show it a strip of the road's middle, and steer otherwise).
    let (sa, sb) = (raw_steer(&a), raw_steer(&b));
    assert!(!sa.is_empty() && sa.len() == sb.len(), "{sa:?} {sb:?}");
    for (x, y) in sa.iter().zip(&sb) {
        assert!((x - y).abs() < 2e-3, "full {x} vs compact {y}");
    }
    // Frames that are not the model's size in a compact episode are refused.
    let ep = compact.join("episode_00001");
    std::fs::copy(
        full.join("episode_00001/CentralRGB_00000.png"),
        ep.join("CentralRGB_00000.png"),
    )
    .unwrap();
    let o = replay(&ep, &tmp.path().join("replay-bad"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success()
            && err.contains("CentralRGB_00000.png: 800x600, but metadata.json says compact"),
        "{err}"
    );
}
