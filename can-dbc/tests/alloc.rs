//! After the DBC is loaded, decoding, encoding, protecting, checking and
//! the candump format allocate nothing (a counting global allocator).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::fmt::Write as _;

use statedrive_can::candump;
use statedrive_can::database::Database;
use statedrive_can::e2e::{self, CounterCheck, RejectCounts};

struct Counting;

thread_local! {
    static COUNT: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: forwards to the system allocator; counting touches only a
// const-initialised thread local, which never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let _ = COUNT.try_with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

#[test]
fn the_codec_allocates_nothing_after_loading() {
    let db = Database::parse(include_str!("../tests_hard_cases.dbc")).unwrap();
    let sd = Database::parse(include_str!("../statedrive.dbc")).unwrap();
    let mut line = heapless::String::<64>::new();
    let mut out = [None; 16];
    let mut counts = RejectCounts::default();
    let mut check = CounterCheck::new(4, 1);
    // The counter sees allocations at all.
    let probe = COUNT.with(Cell::get);
    drop(std::hint::black_box(vec![1u8; 16]));
    assert!(
        COUNT.with(Cell::get) > probe,
        "the counting allocator is not installed"
    );
    let before = COUNT.with(Cell::get);
    for round in 0..1000u32 {
        for m in db.messages().iter().chain(sd.messages()) {
            let mut data = [0u8; 8];
            let data = &mut data[..usize::from(m.dlc)];
            for i in 0..m.signals.len() {
                let _ = m.encode_signal(data, i, f64::from(round) * 0.37 - 100.0);
            }
            e2e::protect(m, data, round as u8);
            m.decode(data, &mut out).unwrap();
            if e2e::checksum(m, data).is_none() {
                counts.add(e2e::Reject::BadChecksum);
            }
            let _ = check.check(round as u8 & 0xF);
        }
        line.clear();
        let frame = candump::parse_line("(1700000000.123456) vcan0 1F0#0011223344556677").unwrap();
        write!(line, "{frame}").unwrap();
    }
    let allocations = COUNT.with(Cell::get) - before;
    assert_eq!(allocations, 0, "the codec allocated {allocations} times");
    assert!(counts.total() > 0); // the hard-case DBC has no checksums: counted
}
