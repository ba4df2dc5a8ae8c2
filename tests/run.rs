//! `statedrive run` with the file backend: frames from an episode or a raw
//! stream, commands into a candump log, a clean stop on SIGTERM with a final
//! safe command, and clear errors for a bad camera or interface.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use std::process::{Command, Stdio};
use std::time::Duration;

use support::{bundle, episode, scratch};

fn statedrive() -> Command {
    support::statedrive()
}

fn drive_frames(log: &str) -> Vec<[f64; 4]> {
    support::logged(
        log,
        "DRIVE_COMMAND",
        &["STEER", "THROTTLE", "BRAKE", "ENGAGED"],
    )
    .into_iter()
    .map(|v| [v[0], v[1], v[2], v[3]])
    .collect()
}

/// `[policy] threads = 2` starts tract's pool of two and drives; 0 threads
/// is refused naming the field.
#[test]
fn two_policy_threads_start_a_pool_and_zero_is_refused() {
    let cfg = scratch().join("two-threads.toml");
    std::fs::write(&cfg, "[policy]\nthreads = 2\n").unwrap();
    for (name, config) in [("one", None), ("two", Some(&cfg))] {
        let log = scratch().join(format!("run-threads-{name}.log"));
        let mut cmd = statedrive();
        cmd.args(["run", "--bundle", bundle().to_str().unwrap()])
            .arg("--camera")
            .arg(format!("episode:{}", episode().display()))
            .args(["--max-frames", "6", "--can-log", log.to_str().unwrap()]);
        if let Some(c) = config {
            cmd.arg("--config").arg(c);
        }
        let out = cmd.output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "{err}");
        assert_eq!(
            err.contains("tract's matrix products on 2 threads"),
            config.is_some(),
            "{err}"
        );
        let drives = drive_frames(&std::fs::read_to_string(&log).unwrap());
        assert!(!drives.is_empty(), "{name} thread(s): no drive command");
    }
    std::fs::write(&cfg, "[policy]\nthreads = 0\n").unwrap();
    let out = statedrive()
        .args(["run", "--bundle", bundle().to_str().unwrap()])
        .args(["--camera", "episode:/nonexistent", "--config"])
        .arg(&cfg)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("policy.threads"),
        "{err}"
    );
}

#[test]
fn runs_an_episode_and_ends_with_a_safe_command() {
    let log = scratch().join("run-episode.log");
    let out = statedrive()
        .args(["run", "--bundle", bundle().to_str().unwrap()])
        .arg("--camera")
        .arg(format!("episode:{}", episode().display()))
        .args(["--max-frames", "15", "--can-log", log.to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("file backend") && err.contains("stopped after 15 frame(s)"),
        "{err}"
    );
    // The start-up, part by part and in all.
    for part in [
        "backbone.onnx",
        "ccm.onnx",
        "follow_lane/stage1.onnx",
        "straight/stage2.onnx",
    ] {
        assert!(
            err.contains(&format!("start-up: {part}: load ")),
            "no start-up line for {part}: {err}"
        );
    }
    assert!(err.contains("start-up: policy ready "), "{err}");
    let drives = drive_frames(&std::fs::read_to_string(&log).unwrap());
    assert!(drives.len() >= 15, "{} drive frames", drives.len());
    // Nothing is received on the file backend: the guard never engages.
    assert!(drives.iter().all(|d| d[3] == 0.0 && d[1] == 0.0));
    assert_eq!(*drives.last().unwrap(), [0.0, 0.0, 0.0, 0.0]);
}

#[test]
fn sigterm_stops_cleanly_with_a_final_safe_command() {
    let log = scratch().join("run-sigterm.log");
    // Frames from a FIFO that a writer keeps full until the runtime goes:
    // a file of frames paced at 20 fps ran out under qemu-user on a loaded
    // machine before five drive commands were out (the camera then ends
    // the run with an error, not the signal).
    let raw = scratch().join("frames.fifo");
    let made = Command::new("mkfifo").arg(&raw).status().unwrap();
    assert!(made.success());
    let fifo = raw.clone();
    std::thread::spawn(move || {
        use std::io::Write;
        let frame = vec![90u8; 320 * 240 * 3];
        if let Ok(mut w) = std::fs::OpenOptions::new().write(true).open(&fifo) {
            // At 20 fps until the reader closes its end (a write error:
            // the run is over).
            while w.write_all(&frame).is_ok() {
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    });
    let mut child = statedrive()
        .args(["run", "--bundle", bundle().to_str().unwrap()])
        .arg("--camera")
        .arg(format!("raw:{}:320x240@20", raw.display()))
        .args(["--can-log", log.to_str().unwrap()])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Wait for the loop to start (planning the bundle takes seconds under
    // emulation), let it drive a while, then stop it.
    let stderr = child.stderr.take().unwrap();
    let (started, loop_started) = std::sync::mpsc::channel();
    let reader = std::thread::spawn(move || {
        let mut all = String::new();
        for line in std::io::BufRead::lines(std::io::BufReader::new(stderr)) {
            let line = line.unwrap();
            if line.contains("loop: camera") {
                let _ = started.send(());
            }
            all.push_str(&line);
            all.push('\n');
        }
        all
    });
    loop_started
        .recv_timeout(Duration::from_secs(300))
        .expect("the loop never started");
    // Let it drive until it has sent a few commands (waiting on progress,
    // not on a clock: under emulation on a loaded machine a second may hold
    // a single frame), then stop it.
    let deadline = std::time::Instant::now() + Duration::from_secs(300);
    while std::time::Instant::now() < deadline
        && drive_frames(&std::fs::read_to_string(&log).unwrap_or_default()).len() <= 5
    {
        std::thread::sleep(Duration::from_millis(100));
    }
    let ok = Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(ok.success());
    let status = child.wait().unwrap();
    let err = reader.join().unwrap();
    assert!(status.success(), "{err}");
    assert!(err.contains("stopped after"), "{err}");
    let drives = drive_frames(&std::fs::read_to_string(&log).unwrap());
    assert!(drives.len() > 5, "{} drive commands: {err}", drives.len());
    assert_eq!(*drives.last().unwrap(), [0.0, 0.0, 0.0, 0.0]);
}

#[test]
fn bad_cameras_and_interfaces_are_clear_errors() {
    let raw = scratch().join("short.rgb");
    std::fs::write(&raw, vec![0u8; 320 * 240 * 3 + 100]).unwrap();
    let out = statedrive()
        .args(["run", "--bundle", bundle().to_str().unwrap()])
        .arg("--camera")
        .arg(format!("raw:{}:320x240@20", raw.display()))
        .args(["--can-log", scratch().join("short.log").to_str().unwrap()])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("cut short"), "{err}");
    for (camera, want) in [
        ("v4l:/dev/video9", "--camera"),
        ("png:/nonexistent@10", "/nonexistent"),
    ] {
        let out = statedrive()
            .args([
                "run",
                "--bundle",
                bundle().to_str().unwrap(),
                "--camera",
                camera,
            ])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && err.contains(want),
            "{camera}: {err}"
        );
    }
    let out = statedrive()
        .args([
            "run",
            "--bundle",
            bundle().to_str().unwrap(),
            "--can",
            "nosuchcan7",
        ])
        .arg("--camera")
        .arg(format!("episode:{}", episode().display()))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("CAN interface nosuchcan7"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn require_rt_refuses_to_start_when_a_real_time_step_fails() {
    // CPU 100000 is beyond CPU_SETSIZE on every machine: the affinity step
    // fails. Without --require-rt that is a warning and the run goes on.
    let run = |extra: &[&str]| {
        statedrive()
            .args(["run", "--policy", "scripted:0.2", "--max-frames", "2"])
            .arg("--camera")
            .arg(format!("episode:{}", episode().display()))
            .args(["--can-log", scratch().join("rt.log").to_str().unwrap()])
            .args(["--cpu", "100000"])
            .args(extra)
            .output()
            .unwrap()
    };
    let out = run(&[]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(err.contains("CPU affinity: not set"), "{err}");
    let out = run(&["--require-rt"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("--require-rt: CPU affinity: CPU 100000 is beyond CPU_SETSIZE"),
        "{err}"
    );
}
