//! The shipped vehicle mappings resolve against their DBCs and convert
//! units; a bad mapping is refused naming the logical signal.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use statedrive_can::database::Database;
use statedrive_can::e2e;
use statedrive_can::mapping::{MappingError, VehicleMapping};

const STATEDRIVE_DBC: &str = include_str!("../statedrive.dbc");
const PROD_DBC: &str = include_str!("../production_example.dbc");
const STATEDRIVE_MAP: &str = include_str!("../mappings/statedrive.toml");
const PROD_MAP: &str = include_str!("../mappings/production_example.toml");

fn both() -> Vec<(Database, VehicleMapping)> {
    [(STATEDRIVE_DBC, STATEDRIVE_MAP), (PROD_DBC, PROD_MAP)]
        .into_iter()
        .map(|(dbc, map)| {
            let db = Database::parse(dbc).expect("dbc");
            let m = VehicleMapping::parse(map, &db).expect("mapping");
            (db, m)
        })
        .collect()
}

#[test]
fn speed_reads_in_m_s_whatever_the_bus_unit() {
    for (db, m) in both() {
        let msg = &db.messages()[m.speed.message];
        let mut data = vec![0u8; usize::from(msg.dlc)];
        m.speed.write(&db, &mut data, 8.5).unwrap();
        e2e::protect(msg, &mut data, 1);
        let v = m.speed.read(&db, &data).unwrap().unwrap();
        assert!((v - 8.5).abs() <= 0.01, "{}: {v}", msg.name);
    }
    // On the production bus the same 8.5 m/s is 30.6 km/h.
    let (db, m) = &both()[1];
    let msg = &db.messages()[m.speed.message];
    let mut data = vec![0u8; 8];
    m.speed.write(db, &mut data, 8.5).unwrap();
    let kph = msg.decode_signal(m.speed.signal, &data).unwrap().unwrap();
    assert!((kph - 30.6).abs() < 0.006, "{kph}");
}

#[test]
fn navigation_values_map_to_carla_codes() {
    let all = both();
    let (_, sd) = &all[0];
    assert_eq!(
        (sd.nav_code(2), sd.nav_code(5), sd.nav_code(7)),
        (Some(2), Some(5), None)
    );
    let (_, prod) = &all[1];
    // Production: 0 straight, 1 left, 2 right, 3 follow road.
    assert_eq!(prod.nav_code(3), Some(2));
    assert_eq!(prod.nav_code(1), Some(3));
    assert_eq!(prod.nav_code(2), Some(4));
    assert_eq!(prod.nav_code(0), Some(5));
    assert_eq!(prod.nav_code(9), None);
    // nav_value is its inverse on the four codes, None elsewhere.
    for code in 2..=5u8 {
        for (_, m) in &all {
            assert_eq!(m.nav_code(m.nav_value(code).unwrap()), Some(code));
        }
    }
    assert_eq!((prod.nav_value(2), prod.nav_value(5)), (Some(3), Some(0)));
    assert_eq!((prod.nav_value(1), prod.nav_value(6)), (None, None));
}

#[test]
fn drive_and_status_each_live_in_one_message() {
    for (db, m) in both() {
        let drive = &db.messages()[m.drive_message()];
        let status = &db.messages()[m.status_message()];
        assert!(
            drive.counter.is_some() && drive.checksum.is_some(),
            "{}",
            drive.name
        );
        assert!(status.cycle_time_ms.is_some(), "{}", status.name);
        assert_eq!(m.rx_messages().len(), 3);
    }
}

#[test]
fn bad_mappings_name_the_logical_signal() {
    let db = Database::parse(STATEDRIVE_DBC).unwrap();
    let cases = [
        (
            STATEDRIVE_MAP.replace("signal = \"SPEED\"", "signal = \"SPD\""),
            "rx.speed",
            "no signal \"SPD\"",
        ),
        (
            STATEDRIVE_MAP.replacen("message = \"DRIVE_COMMAND\"", "message = \"DRIVE_CMD\"", 1),
            "tx.steer",
            "no message \"DRIVE_CMD\"",
        ),
        (
            STATEDRIVE_MAP.replace(
                "message = \"DRIVE_COMMAND\"\nsignal = \"BRAKE\"",
                "message = \"RUNTIME_STATUS\"\nsignal = \"FAULTS\"",
            ),
            "tx.brake",
            "must share one message",
        ),
        (
            STATEDRIVE_MAP.replace("left = 3,", "left = 3, reverse = 9,"),
            "rx.nav_command.values",
            "unknown command",
        ),
        (
            STATEDRIVE_MAP.replace("signal = \"SPEED\"", "signal = \"SPEED\"\nscale = 0"),
            "rx.speed",
            "scale 0",
        ),
    ];
    for (text, logical, problem) in cases {
        match VehicleMapping::parse(&text, &db) {
            Err(MappingError::Binding {
                logical: l,
                problem: p,
            }) => {
                assert_eq!(l, logical);
                assert!(p.contains(problem), "{logical}: {p}");
            }
            other => panic!("{logical}: expected a binding error, got {other:?}"),
        }
    }
    let e =
        VehicleMapping::parse(&STATEDRIVE_MAP.replace("[rx.speed]", "[rx.sped]"), &db).unwrap_err();
    assert!(
        matches!(e, MappingError::Parse(ref s) if s.contains("sped")),
        "{e}"
    );
    assert!(VehicleMapping::parse("not toml = = =", &db).is_err());
}

/// The binding error of a mapping (text) on a DBC (text), or a panic.
fn binding_error(dbc: &str, map: &str) -> (String, String) {
    let db = Database::parse(dbc).unwrap();
    match VehicleMapping::parse(map, &db) {
        Err(MappingError::Binding { logical, problem }) => (logical, problem),
        other => panic!("expected a binding error, got {other:?}"),
    }
}

/// The statedrive mapping with one binding's lines replaced.
fn rebind(section: &str, message: &str, signal: &str, extra: &str) -> String {
    let start = STATEDRIVE_MAP.find(&format!("[{section}]")).unwrap();
    let end = STATEDRIVE_MAP[start + 1..]
        .find("\n[")
        .map_or(STATEDRIVE_MAP.len(), |i| start + 1 + i);
    format!(
        "{}[{section}]\nmessage = \"{message}\"\nsignal = \"{signal}\"\n{extra}\n{}",
        &STATEDRIVE_MAP[..start],
        &STATEDRIVE_MAP[end..]
    )
}

#[test]
fn bindings_are_checked_for_meaning_not_only_names() {
    let nav = "values = { follow_lane = 2, left = 3, right = 4, straight = 5 }";
    let cases: Vec<(String, String, &str, &str)> = vec![
        // Direction: the vehicle does not send what the runtime transmits.
        (
            STATEDRIVE_DBC.into(),
            rebind("rx.speed", "DRIVE_COMMAND", "STEER", ""),
            "rx.speed",
            "message DRIVE_COMMAND is one the runtime transmits (it carries the drive command)",
        ),
        (
            STATEDRIVE_DBC.into(),
            rebind("rx.brake_pedal", "RUNTIME_STATUS", "FAULTS", ""),
            "rx.brake_pedal",
            "message RUNTIME_STATUS is one the runtime transmits (it carries the status)",
        ),
        // Counters and checksums belong to the E2E layer.
        (
            STATEDRIVE_DBC.into(),
            rebind("tx.steer", "DRIVE_COMMAND", "COUNTER", ""),
            "tx.steer",
            "signal COUNTER of DRIVE_COMMAND is the message's counter",
        ),
        (
            STATEDRIVE_DBC.into(),
            rebind("rx.speed", "VEHICLE_SPEED", "CHECKSUM", ""),
            "rx.speed",
            "is the message's checksum",
        ),
        // One binding per signal.
        (
            STATEDRIVE_DBC.into(),
            rebind("tx.brake", "DRIVE_COMMAND", "THROTTLE", ""),
            "tx.brake",
            "signal THROTTLE of DRIVE_COMMAND is already bound to tx.throttle",
        ),
        (
            STATEDRIVE_DBC.into(),
            rebind("rx.accel_pedal", "DRIVER_OVERRIDES", "BRAKE_PEDAL", ""),
            "rx.accel_pedal",
            "already bound to rx.brake_pedal",
        ),
        // The status group in the drive command's message.
        (
            STATEDRIVE_DBC.into(),
            [
                ("tx.guard_state", "STOP_VEHICLE"),
                ("tx.faults", "STOP_PEDESTRIAN"),
                ("tx.tick_latency", "STOP_TRAFFIC_LIGHT"),
                ("tx.deadline_misses", "ENGAGED"),
            ]
            .iter()
            .fold(STATEDRIVE_MAP.to_string(), |text, (section, signal)| {
                let start = text.find(&format!("[{section}]")).unwrap();
                let end = text[start + 1..]
                    .find("\n[")
                    .map_or(text.len(), |i| start + 1 + i);
                format!(
                    "{}[{section}]\nmessage = \"DRIVE_COMMAND\"\nsignal = \"{signal}\"\n{}",
                    &text[..start],
                    &text[end..]
                )
            }),
            "tx.guard_state",
            "the status signals must be in another message than the drive command's (both are in DRIVE_COMMAND)",
        ),
        // The navigation values.
        (
            STATEDRIVE_DBC.into(),
            STATEDRIVE_MAP.replace("left = 3,", "left = 2,"),
            "rx.nav_command.values",
            "follow_lane and left both have value 2",
        ),
        (
            STATEDRIVE_DBC.into(),
            STATEDRIVE_MAP.replace("left = 3,", "left = 300,"),
            "rx.nav_command.values",
            "left = 300 is not a value signal COMMAND of NAV_COMMAND holds (8 unsigned bits, raw 0..=255",
        ),
        (
            // Inside the bits but outside the DBC's [2, 5].
            STATEDRIVE_DBC.into(),
            STATEDRIVE_MAP.replace("left = 3,", "left = 7,"),
            "rx.nav_command.values",
            "left = 7 is not a value signal COMMAND of NAV_COMMAND holds (8 unsigned bits, raw 0..=255, factor 1 / offset 0, range [2, 5])",
        ),
        (
            STATEDRIVE_DBC.into(),
            STATEDRIVE_MAP.replace(", straight = 5", ""),
            "rx.nav_command.values",
            "missing command \"straight\"",
        ),
        (
            STATEDRIVE_DBC.into(),
            rebind("tx.steer", "DRIVE_COMMAND", "STEER", nav),
            "tx.steer",
            "`values` is only for rx.nav_command",
        ),
        // Ranges: what the signal carries must cover the runtime's range.
        (
            STATEDRIVE_DBC.into(),
            rebind("tx.steer", "DRIVE_COMMAND", "STEER", "scale = 0.5"),
            "tx.steer",
            "signal STEER of DRIVE_COMMAND carries [-0.5, 0.5] in the runtime's units",
        ),
        (
            STATEDRIVE_DBC.into(),
            rebind("tx.throttle", "DRIVE_COMMAND", "THROTTLE", "offset = 0.5"),
            "tx.throttle",
            "must cover [0, 1]",
        ),
        (
            STATEDRIVE_DBC.into(),
            rebind("rx.speed", "VEHICLE_SPEED", "SPEED", "offset = 1"),
            "rx.speed",
            "the runtime's value must hold 0",
        ),
        (
            // A 12-bit fault field would clamp the 16 fault bits.
            STATEDRIVE_DBC.replace(
                "SG_ FAULTS : 16|16@1+ (1,0) [0|65535]",
                "SG_ FAULTS : 16|12@1+ (1,0) [0|4095]",
            ),
            STATEDRIVE_MAP.into(),
            "tx.faults",
            "carries [0, 4095] in the runtime's units",
        ),
        (
            // The DBC's range says [0, 1], the bits hold less.
            STATEDRIVE_DBC.replace(
                "SG_ BRAKE : 48|16@1+ (0.0001,0) [0|1]",
                "SG_ BRAKE : 48|12@1+ (0.0001,0) [0|1]",
            ),
            STATEDRIVE_MAP.into(),
            "tx.brake",
            "carries [0, 0.4095] in the runtime's units",
        ),
        (
            // The runtime does not set a multiplexor.
            STATEDRIVE_DBC.replace("SG_ ENGAGED : 12|1@1+", "SG_ ENGAGED M : 12|1@1+"),
            STATEDRIVE_MAP.into(),
            "tx.engaged",
            "is multiplexed or the multiplexor",
        ),
    ];
    for (dbc, map, logical, problem) in cases {
        let (l, p) = binding_error(&dbc, &map);
        assert_eq!(l, logical, "{p}");
        assert!(
            p.contains(problem),
            "{logical}: expected {problem:?}, got {p:?}"
        );
    }
}

#[test]
fn a_wrong_type_names_the_key_and_a_huge_mapping_is_refused() {
    let db = Database::parse(STATEDRIVE_DBC).unwrap();
    let text = rebind("tx.steer", "DRIVE_COMMAND", "STEER", "scale = \"x\"");
    let e = VehicleMapping::parse(&text, &db).unwrap_err();
    assert!(
        matches!(e, MappingError::Parse(ref s) if s.starts_with("tx.steer.scale: ")),
        "{e}"
    );
    let big = format!(
        "{STATEDRIVE_MAP}\n#{}",
        "x".repeat(statedrive_can::mapping::MAX_MAPPING_BYTES)
    );
    assert!(matches!(
        VehicleMapping::parse(&big, &db),
        Err(MappingError::TooLarge { .. })
    ));
    // Both shipped mappings pass every check (both() unwraps them).
    assert_eq!(both().len(), 2);
}
