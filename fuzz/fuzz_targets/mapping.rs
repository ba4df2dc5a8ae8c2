//! Fuzz `VehicleMapping::parse` against the two shipped DBCs: any text is a
//! mapping or an error, never a panic; a mapping that resolves keeps every
//! rule the resolver promises, and its bindings read and write without
//! panicking.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use statedrive_can::database::Database;
use statedrive_can::mapping::VehicleMapping;
use statedrive_can::vehicle::{VehicleSender, VehicleSignals};

fn dbs() -> &'static [Database; 2] {
    static DBS: OnceLock<[Database; 2]> = OnceLock::new();
    DBS.get_or_init(|| {
        [
            Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap(),
            Database::parse(include_str!("../../can-dbc/production_example.dbc")).unwrap(),
        ]
    })
}

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    for db in dbs() {
        let Ok(map) = VehicleMapping::parse(text, db) else {
            continue;
        };
        // The resolver's promises.
        let (drive, status) = (map.drive_message(), map.status_message());
        assert_ne!(drive, status, "drive and status share a message");
        assert!(map.drive.iter().all(|b| b.message == drive));
        assert!(map.status.iter().all(|b| b.message == status));
        for m in map.rx_messages() {
            assert!(m != drive && m != status, "an rx message is transmitted");
        }
        let mut all: Vec<(usize, usize)> = map
            .drive
            .iter()
            .chain(&map.status)
            .chain(&map.overrides())
            .chain([&map.speed, &map.nav_command])
            .map(|b| (b.message, b.signal))
            .collect();
        all.sort_unstable();
        let n = all.len();
        all.dedup();
        assert_eq!(all.len(), n, "two bindings on one signal");
        for code in 2..=5u8 {
            let raw = map.nav_value(code).unwrap();
            assert_eq!(map.nav_code(raw), Some(code));
        }
        // Reading and writing never panics, whatever the values.
        for b in map.drive.iter().chain(&map.status) {
            let m = &db.messages()[b.message];
            let mut payload = vec![0u8; usize::from(m.dlc)];
            for v in [0.0, 0.5, 1.0, -1.0, 1e300, f64::NAN] {
                let _ = b.write(db, &mut payload, v);
                let _ = b.read(db, &payload);
            }
        }
        let sender = VehicleSender::new(db.clone(), map.clone());
        for m in map.rx_messages() {
            for nav in 2..=5u8 {
                let signals = VehicleSignals {
                    speed: 12.5,
                    nav,
                    ..VehicleSignals::default()
                };
                let e = sender.try_encode(m, &signals, 3, false).unwrap();
                if m == map.nav_command.message {
                    let raw = map.nav_command.read(db, e.frame.payload()).unwrap();
                    if let Some(v) = raw {
                        let raw = ((v - map.nav_command.offset) / map.nav_command.scale).round();
                        assert_eq!(map.nav_code(raw as i64), Some(nav), "nav round trip");
                    }
                }
            }
        }
    }
});
