//! How `statedrive run` ends: on every shutdown signal, on a camera FIFO
//! that never gets a writer, and on a fixed heap too small for warm-up, the
//! last drive frame on the bus is the final safe command (disengaged,
//! zeros), and the file backend's log is complete (every line parses).

use std::io::BufRead;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc::{Receiver, channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::support::{self, bundle, scratch};

/// `run` with the file backend, its stderr read line by line.
struct Running {
    child: Child,
    lines: Receiver<String>,
    reader: JoinHandle<String>,
}

impl Running {
    fn start(args: &[&str], log: &Path) -> Running {
        let mut child = support::statedrive()
            .arg("run")
            .args(args)
            .arg("--can-log")
            .arg(log)
            .stdin(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let stderr = child.stderr.take().unwrap();
        let (tx, lines) = channel();
        let reader = std::thread::spawn(move || {
            let mut all = String::new();
            for line in std::io::BufReader::new(stderr).lines() {
                let line = line.unwrap();
                let _ = tx.send(line.clone());
                all.push_str(&line);
                all.push('\n');
            }
            all
        });
        Running {
            child,
            lines,
            reader,
        }
    }

    /// Wait for a stderr line containing `what`.
    fn wait_for(&self, what: &str, limit: Duration) {
        let t0 = Instant::now();
        while t0.elapsed() < limit {
            if let Ok(line) = self.lines.recv_timeout(Duration::from_millis(100))
                && line.contains(what)
            {
                return;
            }
        }
        panic!("no line with {what:?} within {limit:?}");
    }

    fn signal(&self, name: &str) {
        let ok = Command::new("kill")
            .args([&format!("-{name}"), &self.child.id().to_string()])
            .status()
            .unwrap();
        assert!(ok.success());
    }

    /// Wait for the exit (at most `limit`): its status and all of stderr.
    fn finish(mut self, limit: Duration) -> (std::process::ExitStatus, String) {
        let t0 = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                return (s, self.reader.join().unwrap());
            }
            if t0.elapsed() > limit {
                let _ = self.child.kill();
                panic!("still running {limit:?} after the signal");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

fn drives(log: &Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(log).unwrap();
    support::logged(
        &text,
        "DRIVE_COMMAND",
        &["STEER", "THROTTLE", "BRAKE", "ENGAGED"],
    )
}

/// The final safe command is one frame more than the loop's own: the
/// stop line counts the drive commands the schedule sent (`TX N drive
/// command(s)`), and the log must hold exactly one more. (With the file
/// backend the guard never engages, so every drive frame is zeros: the
/// count is what tells the final one from the others.)
fn assert_final_command(log: &Path, err: &str) {
    let d = drives(log);
    let sent: usize = err
        .split("TX ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no TX count in: {err}"));
    assert_eq!(d.len(), sent + 1, "{err}");
    assert_eq!(*d.last().unwrap(), vec![0.0; 4], "{err}");
}

fn raw_frames(name: &str, frames: usize) -> String {
    let raw = scratch().join(name);
    std::fs::write(&raw, vec![90u8; 8 * 6 * 3 * frames]).unwrap();
    format!("raw:{}:8x6@20", raw.display())
}

#[test]
fn sighup_and_sigquit_end_like_sigterm() {
    for sig in ["HUP", "QUIT", "TERM", "INT"] {
        let log = scratch().join(format!("sig-{sig}.log"));
        let camera = raw_frames(&format!("sig-{sig}.rgb"), 2000);
        let run = Running::start(&["--policy", "scripted:0.3", "--camera", &camera], &log);
        run.wait_for("loop: camera", Duration::from_secs(60));
        std::thread::sleep(Duration::from_millis(400));
        run.signal(sig);
        let (status, err) = run.finish(Duration::from_secs(5));
        assert!(status.success(), "SIG{sig}: {status:?} {err}");
        assert!(err.contains("shutdown signal"), "SIG{sig}: {err}");
        assert!(drives(&log).len() > 3, "SIG{sig}: {err}");
        assert_final_command(&log, &err);
    }
}

#[test]
fn a_camera_fifo_without_a_writer_is_camera_stale_and_stops_on_sigterm() {
    let fifo = scratch().join("no-writer.fifo");
    support::mkfifo(&fifo);
    let log = scratch().join("fifo.log");
    let camera = format!("raw:{}:8x6@20", fifo.display());
    let run = Running::start(&["--policy", "scripted:0.3", "--camera", &camera], &log);
    // The default camera timeout is 250 ms: the fault is logged after it.
    run.wait_for("faults: camera_stale", Duration::from_secs(30));
    std::thread::sleep(Duration::from_millis(300));
    // The status heartbeat says so on the bus, in the log already (the file
    // backend writes each frame as it is sent).
    let text = std::fs::read_to_string(&log).unwrap();
    let status = support::logged(&text, "RUNTIME_STATUS", &["FAULTS"]);
    let stale = statedrive::control::guard::Faults::CAMERA_STALE.0 as f64;
    assert!(
        status.iter().any(|s| s[0] == stale),
        "no status with FAULTS = camera_stale: {status:?}"
    );
    let t0 = Instant::now();
    run.signal("TERM");
    let (status, err) = run.finish(Duration::from_secs(1));
    assert!(t0.elapsed() < Duration::from_secs(1));
    assert!(status.success(), "{err}");
    // No frame ever came: nothing ticked, but the final command went out.
    assert_eq!(drives(&log), vec![vec![0.0; 4]], "{err}");
    assert_final_command(&log, &err);
}

#[test]
fn a_heap_too_small_for_warm_up_still_sends_the_final_command() {
    let cfg = scratch().join("tiny-heap.toml");
    std::fs::write(&cfg, "[memory]\nheap_mb = 1\n").unwrap();
    let log = scratch().join("tiny-heap.log");
    let camera = raw_frames("tiny-heap.rgb", 400);
    let run = Running::start(
        &[
            "--bundle",
            bundle().to_str().unwrap(),
            "--camera",
            &camera,
            "--config",
            cfg.to_str().unwrap(),
        ],
        &log,
    );
    let (status, err) = run.finish(Duration::from_secs(300));
    assert_eq!(status.code(), Some(1), "{err}");
    let last = err.lines().last().unwrap();
    assert!(
        last.starts_with("error: warm-up needed more than the 1 MiB fixed heap"),
        "{err}"
    );
    assert_final_command(&log, &err);
}
