//! After the DBC is loaded, decoding, encoding, protecting, checking and
//! the candump format allocate nothing (a counting global allocator).
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::fmt::Write as _;

use statedrive_can::candump;
use statedrive_can::database::Database;
use statedrive_can::e2e::{self, CounterCheck, RejectCounts};

// The workspace's one counting allocator, shared with the runtime's tests.
#[path = "../../tests/support/counting.rs"]
mod counting;
use counting::{Counting, assert_installed, counts};

#[global_allocator]
static ALLOC: Counting = Counting;

#[test]
fn the_codec_allocates_nothing_after_loading() {
    let db = Database::parse(include_str!("../tests_hard_cases.dbc")).unwrap();
    let sd = Database::parse(include_str!("../statedrive.dbc")).unwrap();
    let mut line = heapless::String::<64>::new();
    let mut out = [None; 16];
    let mut rejects = RejectCounts::default();
    let mut check = CounterCheck::new(4, 1);
    assert_installed();
    let before = counts().ours;
    for round in 0..1000u32 {
        for m in db.messages().iter().chain(sd.messages()) {
            let mut data = [0u8; 8];
            let data = &mut data[..usize::from(m.dlc)];
            for i in 0..m.signals.len() {
                let _ = m.encode_signal(data, i, f64::from(round) * 0.37 - 100.0);
            }
            e2e::protect(m, &e2e::Protection::default_for(m), data, round as u8);
            m.decode(data, &mut out).unwrap();
            if e2e::checksum(m, &e2e::Protection::default_for(m), data).is_none() {
                rejects.add(e2e::Reject::BadChecksum);
            }
            let _ = check.check(round as u8 & 0xF);
        }
        line.clear();
        let frame = candump::parse_line("(1700000000.123456) vcan0 1F0#0011223344556677").unwrap();
        write!(line, "{frame}").unwrap();
    }
    let allocations = counts().ours - before;
    assert_eq!(allocations, 0, "the codec allocated {allocations} times");
    assert!(rejects.total() > 0); // the hard-case DBC has no checksums: counted
}
