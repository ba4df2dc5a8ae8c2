//! Fuzz frame decoding on statedrive.dbc and the hard-case DBC: any ID and
//! payload is decoded or rejected, never a panic; checksums and counters too.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use statedrive_can::database::Database;
use statedrive_can::e2e::{self, CounterCheck};

fn dbs() -> &'static [Database; 2] {
    static DBS: OnceLock<[Database; 2]> = OnceLock::new();
    DBS.get_or_init(|| {
        [
            Database::parse(include_str!("../../can-dbc/statedrive.dbc")).unwrap(),
            Database::parse(include_str!("../../can-dbc/tests_hard_cases.dbc")).unwrap(),
        ]
    })
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 3 {
        return;
    }
    let db = &dbs()[usize::from(data[0] & 1)];
    let msgs = db.messages();
    let m = &msgs[usize::from(data[1]) % msgs.len()];
    let payload = &data[2..data.len().min(2 + 9)];
    let mut out = [None; 16];
    let _ = m.decode(payload, &mut out);
    let _ = e2e::checksum(m, &statedrive_can::e2e::Protection::default_for(m), payload);
    let mut c = CounterCheck::new(4, data[0] >> 4);
    for &b in payload {
        let _ = c.check(b);
    }
});
