//! Bad inputs: CAN. Payloads and IDs on the command line that are not
//! strictly hex or decimal, DBC files that are devices or too large, DBCs
//! whose attributes, signals or names contradict each other, mappings that
//! bind the runtime's signals against their meaning, candump logs with
//! remote and error frames, and float values beyond what the signal holds.
//! Each case runs the `statedrive` binary and asserts its exact answer;
//! nothing here needs a bundle (the vehicle interface is loaded, and
//! refused, before the bundle is opened).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Duration;

use crate::support::{self, scratch, statedrive};

fn can_dbc(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../can-dbc")
        .join(name)
}

fn dbc() -> PathBuf {
    can_dbc("statedrive.dbc")
}

fn mapping() -> PathBuf {
    can_dbc("mappings/statedrive.toml")
}

/// Run a command for at most 20 s: its exit code, stdout and stderr.
fn run(cmd: &mut std::process::Command) -> (Option<i32>, String, String) {
    let limit = Duration::from_secs(20);
    let (status, out, err) = support::run_with_limit(cmd, limit);
    let status = status.unwrap_or_else(|| panic!("still running after {limit:?}: {err}"));
    (status.code(), out, err)
}

/// The command must fail with exit code 1 and end on one `error:` line,
/// after at most some warnings (a DBC's messages left out), print nothing on
/// stdout, and say every one of `wants`.
fn refused(cmd: &mut std::process::Command, wants: &[&str]) -> String {
    let (code, out, err) = run(cmd);
    assert_eq!(code, Some(1), "stdout {out:?}, stderr {err:?}");
    assert!(out.is_empty(), "{out}");
    let lines: Vec<&str> = err.lines().collect();
    assert!(
        lines.last().is_some_and(|l| l.starts_with("error: ")),
        "{err}"
    );
    assert!(
        lines[..lines.len() - 1]
            .iter()
            .all(|l| l.starts_with("WARN")),
        "not warnings then one error: {err}"
    );
    for want in wants {
        assert!(err.contains(want), "{want:?} not in {err}");
    }
    err
}

fn decode(dbc: &Path, id: &str, data: &str) -> std::process::Command {
    let mut c = statedrive();
    c.args(["can", "decode", "--dbc"])
        .arg(dbc)
        .args(["--id", id, "--data", data]);
    c
}

#[test]
fn payload_hex_is_parsed_strictly_naming_the_character() {
    // Slicing this on byte 2 panicked (exit 101): 'é' is two bytes.
    refused(
        &mut decode(&dbc(), "0x1A0", "aé0"),
        &["--data \"aé0\": character 2 ('é') is not a hex digit"],
    );
    // u8::from_str_radix took "+F" for 0x0F: this decoded as 0F0F0F0F.
    refused(
        &mut decode(&dbc(), "0x1A0", "+F+F+F+F"),
        &["character 1 ('+') is not a hex digit"],
    );
    refused(
        &mut decode(&dbc(), "0x1A0", "00112"),
        &["5 hex digits; a payload is an even number of them"],
    );
    refused(
        &mut decode(&dbc(), "0x1A0", &"00".repeat(65)),
        &["65 bytes, more than a CAN payload's 64"],
    );
    // Spaces between bytes are the documented form.
    let (code, out, err) = run(&mut decode(&dbc(), "0x1A0", "00 00 00 00"));
    assert_eq!(code, Some(0), "{err}");
    assert!(out.contains("\"message\":\"VEHICLE_SPEED\""), "{out}");
}

#[test]
fn ids_are_parsed_strictly_naming_the_character() {
    // `+416` parsed as 416 and `0x+1A0` as 0x1A0.
    refused(
        &mut decode(&dbc(), "+416", "00000000"),
        &["--id \"+416\": character 1 ('+') is not a decimal digit"],
    );
    refused(
        &mut decode(&dbc(), "0x+1A0", "00000000"),
        &["--id \"0x+1A0\": character 3 ('+') is not a hex digit"],
    );
    refused(
        &mut decode(&dbc(), "0x1G0", "00000000"),
        &["character 4 ('G') is not a hex digit"],
    );
    refused(
        &mut decode(&dbc(), "0x20000000", "00000000"),
        &["exceeds 29 bits"],
    );
    let (code, out, _) = run(&mut decode(&dbc(), "416", "00000000"));
    assert_eq!(code, Some(0));
    assert!(out.contains("VEHICLE_SPEED"), "{out}");
}

#[test]
fn a_dbc_that_is_a_device_or_too_large_is_not_read() {
    // /dev/zero was read whole (until memory ran out).
    refused(
        &mut decode(Path::new("/dev/zero"), "0x1A0", "00000000"),
        &["/dev/zero: not a regular file (a character device)"],
    );
    // A sparse file one byte over the 16 MiB limit: refused by its size.
    let big = scratch().join("big.dbc");
    let f = std::fs::File::create(&big).unwrap();
    f.set_len(16 * 1024 * 1024 + 1).unwrap();
    refused(
        &mut decode(&big, "0x1A0", "00000000"),
        &["big.dbc", "16777217 bytes", "16777216"],
    );
}

/// `statedrive replay` with this DBC and mapping is refused before the loop
/// (one error line holding every `wants`) and writes nothing.
fn replay_refused(name: &str, dbc: &Path, mapping: &Path, wants: &[&str]) {
    let out = scratch().join(format!("replay-{name}"));
    refused(
        statedrive()
            .args([
                "replay",
                "--bundle",
                "/nonexistent",
                "--episode",
                "/nonexistent",
            ])
            .arg("--out")
            .arg(&out)
            .arg("--dbc")
            .arg(dbc)
            .arg("--mapping")
            .arg(mapping),
        wants,
    );
    assert!(!out.exists());
}

/// The default DBC with each `(from, to)` replaced, written to the scratch folder.
fn edited_dbc(name: &str, edits: &[(&str, &str)]) -> PathBuf {
    let mut text = std::fs::read_to_string(dbc()).unwrap();
    for (from, to) in edits {
        assert!(text.contains(from), "{from}");
        text = text.replace(from, to);
    }
    let path = scratch().join(name);
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn dbcs_with_contradictions_leave_the_message_out_and_the_runtime_refuses_them() {
    let cycle_10 = "BA_ \"GenMsgCycleTime\" BO_ 416 10;";
    for (name, edits, wants) in [
        (
            "cycle-over-range.dbc",
            &[(cycle_10, "BA_ \"GenMsgCycleTime\" BO_ 416 70000;")][..],
            &[
                "message VEHICLE_SPEED",
                "GenMsgCycleTime 70000",
                "declared range [0, 65535]",
            ][..],
        ),
        (
            // No declared range: the runtime's own bound still holds.
            "cycle-u32-max.dbc",
            &[
                (
                    "BA_DEF_ BO_ \"GenMsgCycleTime\" INT 0 65535;",
                    "BA_DEF_ BO_ \"GenMsgCycleTime\" INT 0 0;",
                ),
                (cycle_10, "BA_ \"GenMsgCycleTime\" BO_ 416 4294967295;"),
            ][..],
            &[
                "message VEHICLE_SPEED",
                "GenMsgCycleTime 4294967295 ms",
                "1..=10000 ms",
            ][..],
        ),
        (
            "overlap.dbc",
            &[(" SG_ SPEED : 16|16@1+", " SG_ SPEED : 10|16@1+")][..],
            &["message VEHICLE_SPEED, signal SPEED: its bits overlap signal COUNTER"][..],
        ),
        (
            "duplicate-signal.dbc",
            &[(" SG_ ACCEL_PEDAL : 17|1@1+", " SG_ BRAKE_PEDAL : 17|1@1+")][..],
            &["message DRIVER_OVERRIDES, signal BRAKE_PEDAL: defined twice"][..],
        ),
        (
            "duplicate-name.dbc",
            &[(
                "BO_ 432 NAV_COMMAND: 3 VEHICLE",
                "BO_ 432 VEHICLE_SPEED: 3 VEHICLE",
            )][..],
            &["message VEHICLE_SPEED: the name is used twice (IDs 0x1a0 and 0x1b0)"][..],
        ),
    ] {
        let path = edited_dbc(name, edits);
        // The message at fault is left out (a warning naming it), so a frame
        // of it is not decoded; the runtime binds it, so it refuses the file.
        let (id, data) = match name {
            "duplicate-signal.dbc" => ("0x1A4", "00000000"),
            "duplicate-name.dbc" => ("0x1B0", "000000"),
            _ => ("0x1A0", "00000000"),
        };
        refused(&mut decode(&path, id, data), wants);
        // The runtime's commands refuse it too, before anything else.
        replay_refused(name, &path, &mapping(), wants);
    }
}

/// The default mapping with `from` replaced by `to`, written to the scratch folder.
fn edited_mapping(name: &str, from: &str, to: &str) -> PathBuf {
    let text = std::fs::read_to_string(mapping()).unwrap();
    assert!(text.contains(from), "{from}");
    let path = scratch().join(name);
    std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    path
}

#[test]
fn mappings_against_their_meaning_are_refused_before_the_loop() {
    for (name, from, to, wants) in [
        (
            "rx-speed-in-drive.toml",
            "message = \"VEHICLE_SPEED\"\nsignal = \"SPEED\"",
            "message = \"DRIVE_COMMAND\"\nsignal = \"STEER\"",
            &[
                "mapping `rx.speed`",
                "message DRIVE_COMMAND is one the runtime transmits",
            ][..],
        ),
        (
            "steer-on-counter.toml",
            "message = \"DRIVE_COMMAND\"\nsignal = \"STEER\"",
            "message = \"DRIVE_COMMAND\"\nsignal = \"COUNTER\"",
            &["mapping `tx.steer`", "is the message's counter"][..],
        ),
        (
            "brake-on-throttle.toml",
            "message = \"DRIVE_COMMAND\"\nsignal = \"BRAKE\"",
            "message = \"DRIVE_COMMAND\"\nsignal = \"THROTTLE\"",
            &["mapping `tx.brake`", "already bound to tx.throttle"][..],
        ),
        (
            "nav-duplicate.toml",
            "left = 3,",
            "left = 2,",
            &[
                "mapping `rx.nav_command.values`",
                "follow_lane and left both have value 2",
            ][..],
        ),
        (
            "nav-unholdable.toml",
            "left = 3,",
            "left = 1000,",
            &["left = 1000 is not a value signal COMMAND of NAV_COMMAND holds"][..],
        ),
        (
            "steer-narrow.toml",
            "message = \"DRIVE_COMMAND\"\nsignal = \"STEER\"",
            "message = \"DRIVE_COMMAND\"\nsignal = \"STEER\"\nscale = 0.25",
            &[
                "mapping `tx.steer`",
                "carries [-0.25, 0.25]",
                "must cover [-1, 1]",
            ][..],
        ),
        (
            "scale-type.toml",
            "message = \"DRIVE_COMMAND\"\nsignal = \"STEER\"",
            "message = \"DRIVE_COMMAND\"\nsignal = \"STEER\"\nscale = \"fast\"",
            &["tx.steer.scale"][..],
        ),
    ] {
        let path = edited_mapping(name, from, to);
        replay_refused(name, &dbc(), &path, wants);
    }
}

#[test]
fn an_engage_input_on_a_slow_message_is_refused_like_an_override() {
    // A cruise-control message of its own at 10 s: 100 s of staleness with
    // the default 10 periods, which the brake pedal's message may not have.
    let cruise = "BO_ 448 CRUISE_STATE: 1 VEHICLE\n SG_ CRUISE_ON : 0|1@1+ (1,0) [0|1] \"\" RUNTIME\n SG_ CRUISE_CANCEL : 1|1@1+ (1,0) [0|1] \"\" RUNTIME\n\nBO_ 512 DRIVE_COMMAND";
    let cycle = "BA_ \"GenMsgCycleTime\" BO_ 528 100;";
    let dbc = edited_dbc(
        "slow-cruise.dbc",
        &[
            ("BO_ 512 DRIVE_COMMAND", cruise),
            (
                cycle,
                &format!("{cycle}\nBA_ \"GenMsgCycleTime\" BO_ 448 10000;"),
            ),
        ],
    );
    for (name, from, to, input) in [
        (
            "engage-slow.toml",
            "message = \"DRIVER_OVERRIDES\"\nsignal = \"ENGAGE_BUTTON\"\nmode = \"button\"",
            "message = \"CRUISE_STATE\"\nsignal = \"CRUISE_ON\"\nmode = \"level\"",
            "engage",
        ),
        (
            "disengage-slow.toml",
            "message = \"DRIVER_OVERRIDES\"\nsignal = \"CANCEL_BUTTON\"",
            "message = \"CRUISE_STATE\"\nsignal = \"CRUISE_CANCEL\"",
            "disengage",
        ),
    ] {
        let path = edited_mapping(name, from, to);
        let wants = format!(
            "{input}: a timeout of 100000 ms (timeouts.stale_periods 10 x the 10000 ms cycle time of CRUISE_STATE)"
        );
        replay_refused(
            name,
            &dbc,
            &path,
            &[wants.as_str(), "10000 ms the guard allows"],
        );
    }
}

fn log(lines: &str) -> (Option<i32>, Vec<serde_json::Value>, String) {
    static N: AtomicUsize = AtomicUsize::new(0);
    let path = scratch().join(format!("log-{}.log", N.fetch_add(1, Ordering::Relaxed)));
    std::fs::write(&path, lines).unwrap();
    let (code, out, err) = run(statedrive()
        .args(["can", "log", "--dbc"])
        .arg(dbc())
        .arg(&path));
    let json = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (code, json, err)
}

#[test]
fn remote_and_error_frames_in_a_log_are_never_decoded_as_data() {
    // `1A0#R4` decoded as four zero bytes: a VEHICLE_SPEED of 0 m/s.
    let (code, json, err) = log("(1700000000.000000) vcan0 1A0#R4\n\
         (1700000000.000100) vcan0 1A0#R\n\
         (1700000000.000200) vcan0 20000080#0000000000000000\n");
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(json.len(), 3);
    for (v, dlc) in json[..2].iter().zip([4, 0]) {
        assert_eq!(v["error"], "remote_frame", "{v}");
        assert_eq!(v["remote"], true, "{v}");
        assert_eq!(v["dlc"], dlc, "{v}");
        assert!(v.get("signals").is_none(), "decoded as data: {v}");
    }
    assert_eq!(json[2]["error"], "error_frame", "{}", json[2]);
    assert_eq!(json[2]["class"], "0x80");
    assert!(json[2].get("signals").is_none());
    assert!(
        err.contains("3 remote or error frame(s): no data, not decoded"),
        "{err}"
    );
    // Bad CAN FD lines and over-long data stay malformed lines, named by line.
    let (code, json, err) = log("(1700000000.000000) vcan0 1A0##800000000\n\
         (1700000000.000100) vcan0 1A0#000000000000000000\n");
    assert_eq!((code, json.len()), (Some(1), 0));
    assert!(err.contains(":1: bad CAN FD frame"), "{err}");
    assert!(err.contains(":2: bad data"), "{err}");
    assert!(err.contains("2 malformed line(s)"), "{err}");
}

#[test]
fn a_log_that_is_one_endless_line_is_refused_by_its_line_length() {
    let path = scratch().join("endless.log");
    std::fs::write(&path, vec![b'0'; 1 << 20]).unwrap();
    refused(
        statedrive()
            .args(["can", "log", "--dbc"])
            .arg(dbc())
            .arg(&path),
        &["endless.log:1: line longer than 512 bytes"],
    );
    refused(
        statedrive()
            .args(["can", "log", "--dbc"])
            .arg(dbc())
            .arg("/dev/zero"),
        &["/dev/zero: not a regular file"],
    );
}

#[test]
fn a_float_beyond_its_type_is_clamped_and_reported_nan_refused() {
    let hard = can_dbc("tests_hard_cases.dbc");
    let encode = |value: &str| {
        let mut c = statedrive();
        c.args(["can", "encode", "--dbc"])
            .arg(&hard)
            .args(["--message", "FLOATS", "--set"])
            .arg(format!("F32={value}"));
        c
    };
    // 1e300 went out as +inf (0000807F) with no clamp reported.
    let (code, out, err) = run(&mut encode("1e300"));
    assert_eq!(code, Some(0), "{err}");
    assert_eq!(out.trim(), "FFFF7F7F00000000", "f32::MAX, little endian");
    assert!(
        err.contains("clamped to the signal's range") && err.contains("\"F32\":\"high\""),
        "{err}"
    );
    let (_, out, err) = run(&mut encode("-1e39"));
    assert_eq!(out.trim(), "FFFF7FFF00000000", "-f32::MAX");
    assert!(err.contains("\"F32\":\"low\""), "{err}");
    refused(&mut encode("nan"), &["F32", "not finite"]);
}
