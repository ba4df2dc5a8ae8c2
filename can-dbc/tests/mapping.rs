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
        e2e::protect(msg, &e2e::Protection::default_for(msg), &mut data, 1);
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
        (
            // A change of page is no button press.
            STATEDRIVE_DBC.replace(
                "SG_ ENGAGE_BUTTON : 19|1@1+",
                "SG_ ENGAGE_BUTTON M : 19|1@1+",
            ),
            STATEDRIVE_MAP.into(),
            "rx.engage",
            "signal ENGAGE_BUTTON of DRIVER_OVERRIDES is a multiplexor",
        ),
        (
            STATEDRIVE_DBC.replace(
                "SG_ CANCEL_BUTTON : 20|1@1+",
                "SG_ CANCEL_BUTTON M : 20|1@1+",
            ),
            STATEDRIVE_MAP.into(),
            "rx.disengage",
            "signal CANCEL_BUTTON of DRIVER_OVERRIDES is a multiplexor",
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

/// The statedrive mapping with an `[e2e]` table added (before `[rx.speed]`,
/// where a TOML table may go).
fn with_e2e(e2e: &str) -> String {
    STATEDRIVE_MAP.replacen("[rx.speed]", &format!("{e2e}\n\n[rx.speed]"), 1)
}

#[test]
fn the_mapping_chooses_each_messages_end_to_end_scheme() {
    use statedrive_can::e2e::Scheme;
    let db = Database::parse(STATEDRIVE_DBC).unwrap();
    // Without an [e2e] table: AUTOSAR E2E P1 wherever a message has a checksum.
    let plain = VehicleMapping::parse(STATEDRIVE_MAP, &db).unwrap();
    for (i, m) in db.messages().iter().enumerate() {
        let p = plain.protection(i);
        assert_eq!(p.checksum, m.checksum, "{}", m.name);
        assert_eq!(p.scheme, Scheme::AutosarP1, "{}", m.name);
        assert_eq!(p.max_lost, 1);
    }
    let map = VehicleMapping::parse(
        &with_e2e(
            "[e2e]\nscheme = \"toyota\"\nmax_lost = 3\n\n\
             [e2e.messages.DRIVE_COMMAND]\nscheme = \"vw_mqb\"\nmagic = 0x5A\ncounter_step = 1\n\n\
             [e2e.messages.RUNTIME_STATUS]\nscheme = \"none\"\n",
        ),
        &db,
    )
    .unwrap();
    let by = |name: &str| map.protection(db.by_name(name).unwrap().0);
    assert_eq!(by("VEHICLE_SPEED").scheme, Scheme::Toyota);
    assert_eq!(by("VEHICLE_SPEED").max_lost, 3);
    assert_eq!(by("DRIVE_COMMAND").scheme, Scheme::VwMqb);
    assert_eq!(by("DRIVE_COMMAND").magic, Some([0x5A; 16]));
    assert_eq!(by("RUNTIME_STATUS").scheme, Scheme::None);
    assert_eq!(by("RUNTIME_STATUS").checksum, None);
    assert!(by("RUNTIME_STATUS").counter.is_some());
    // A frame protected under the message's scheme verifies under it only.
    let (si, speed) = db.by_name("VEHICLE_SPEED").unwrap();
    let mut data = vec![0u8; usize::from(speed.dlc)];
    map.speed.write(&db, &mut data, 12.0).unwrap();
    e2e::protect(speed, map.protection(si), &mut data, 3);
    assert_eq!(
        e2e::checksum_ok(speed, map.protection(si), &data),
        Some(true)
    );
    assert_eq!(
        e2e::checksum_ok(speed, plain.protection(si), &data),
        Some(false)
    );
}

#[test]
fn bad_e2e_tables_name_the_message_and_what_is_wrong() {
    let db = Database::parse(STATEDRIVE_DBC).unwrap();
    for (e2e, logical, want) in [
        (
            "[e2e]\nscheme = \"crc99\"",
            "e2e.scheme",
            "unknown scheme \"crc99\" (the schemes: none, autosar_p1, toyota",
        ),
        (
            "[e2e.messages.NOPE]\nscheme = \"toyota\"",
            "e2e.messages.NOPE",
            "the DBC has no message \"NOPE\"",
        ),
        (
            "[e2e]\nscheme = \"honda\"",
            "e2e.scheme",
            "message VEHICLE_SPEED (which the runtime uses): scheme honda writes its checksum into an unsigned 4-bit signal",
        ),
        (
            "[e2e.messages.VEHICLE_SPEED]\ncounter = \"SPEED\"",
            "e2e.messages.VEHICLE_SPEED",
            "counter SPEED must be unsigned and at most 8 bits, not 16 bits",
        ),
        (
            "[e2e.messages.VEHICLE_SPEED]\nchecksum = \"CRC\"",
            "e2e.messages.VEHICLE_SPEED",
            "message VEHICLE_SPEED has no checksum signal \"CRC\"",
        ),
        (
            "[e2e.messages.VEHICLE_SPEED]\nscheme = \"vw_mqb\"\nmagic = [1, 2, 3]",
            "e2e.messages.VEHICLE_SPEED",
            "magic: 3 values; one per counter value, 16, or a single one",
        ),
        (
            "[e2e.messages.VEHICLE_SPEED]\nmagic = 7",
            "e2e.messages.VEHICLE_SPEED",
            "magic values are for scheme vw_mqb, not autosar_p1",
        ),
        (
            "[e2e.messages.VEHICLE_SPEED]\ncounter_step = 0",
            "e2e.messages.VEHICLE_SPEED",
            "counter step 0 does not fit the 4-bit counter",
        ),
    ] {
        match VehicleMapping::parse(&with_e2e(e2e), &db) {
            Err(MappingError::Binding {
                logical: l,
                problem,
            }) => {
                assert_eq!(l, logical, "{e2e}: {problem}");
                assert!(
                    problem.contains(want),
                    "{e2e}: expected {want:?}, got {problem:?}"
                );
            }
            other => panic!("{e2e}: {other:?}"),
        }
    }
    // An unknown key is a parse error naming it.
    let e = VehicleMapping::parse(&with_e2e("[e2e]\nschem = \"toyota\""), &db).unwrap_err();
    assert!(e.to_string().contains("e2e"), "{e}");
    // The E2E layer's counter, named in the table, cannot be bound as data.
    let e = VehicleMapping::parse(
        &with_e2e("[e2e.messages.DRIVER_OVERRIDES]\ncounter = \"BRAKE_PEDAL\""),
        &db,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("rx.brake_pedal") && e.contains("is the message's counter"),
        "{e}"
    );
}

#[test]
fn a_mapping_binding_a_message_the_codec_left_out_is_refused_naming_it() {
    // VEHICLE_SPEED's signal overlaps its counter: the message is left out.
    let dbc = STATEDRIVE_DBC.replacen(" SG_ SPEED : 16|16@1+", " SG_ SPEED : 10|16@1+", 1);
    assert_ne!(dbc, STATEDRIVE_DBC);
    let db = Database::parse(&dbc).unwrap();
    assert_eq!(db.skipped().len(), 1);
    let e = VehicleMapping::parse(STATEDRIVE_MAP, &db)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(
            "mapping `rx.speed`: message VEHICLE_SPEED is in the DBC but cannot be used (overlap)"
        ),
        "{e}"
    );
    assert!(e.contains("its bits overlap signal COUNTER"), "{e}");
}
