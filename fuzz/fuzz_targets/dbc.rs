//! Fuzz the DBC loader: any text gives a database or an error, never a panic,
//! and every layout it accepts decodes and encodes a full payload.
#![no_main]

use libfuzzer_sys::fuzz_target;
use statedrive_can::database::Database;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(db) = Database::parse(text) else {
        return;
    };
    for m in db.messages() {
        let mut payload = vec![0xA5u8; usize::from(m.dlc)];
        let mut out = vec![None; m.signals.len()];
        m.decode(&payload, &mut out)
            .expect("a loaded layout decodes its own DLC");
        for i in 0..m.signals.len() {
            let _ = m.encode_signal(&mut payload, i, 1.0);
        }
    }
});
