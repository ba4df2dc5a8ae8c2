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
