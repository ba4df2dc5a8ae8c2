//! The tests' counting allocator: every allocation on a thread is counted
//! (blocks, bytes, live bytes), attributed to "ours" or to the engine while
//! [`engine`] says the thread is inside an engine run (tract), and
//! forwarded to the system allocator unchanged. One module for every test
//! crate that counts (the runtime's and can-dbc's); each installs it with
//! `#[global_allocator] static A: Counting = Counting;`. Counts are per
//! thread, so the test harness's other threads never add noise.
#![allow(dead_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

/// The allocator.
pub struct Counting;

/// Allocation counts of one thread.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Counts {
    /// Allocations (and reallocations) outside engine runs.
    pub ours: u64,
    /// Bytes they asked for.
    pub ours_bytes: u64,
    /// Allocations inside engine runs.
    pub engine: u64,
    /// Bytes they asked for.
    pub engine_bytes: u64,
    /// Bytes allocated and not yet freed (both kinds).
    pub live: i64,
}

thread_local! {
    static IN_ENGINE: Cell<bool> = const { Cell::new(false) };
    static COUNTS: Cell<Counts> = const {
        Cell::new(Counts { ours: 0, ours_bytes: 0, engine: 0, engine_bytes: 0, live: 0 })
    };
}

/// This thread's counts so far.
pub fn counts() -> Counts {
    COUNTS.with(Cell::get)
}

/// Fail unless this allocator is the global one (a count that never moves
/// would make every "0 allocations" meaningless).
pub fn assert_installed() {
    let before = counts().ours;
    drop(std::hint::black_box(vec![1u8; 16]));
    assert!(
        counts().ours > before,
        "the counting allocator is not installed"
    );
}

/// Mark this thread as inside (`true`) or outside an engine run: the
/// policy's engine hook.
pub fn engine(entering: bool) {
    IN_ENGINE.with(|c| c.set(entering));
}

fn count(bytes: usize, live: i64) {
    // `try_with`: the allocator may run while thread locals are torn down.
    let engine = IN_ENGINE.try_with(Cell::get).unwrap_or(false);
    let _ = COUNTS.try_with(|c| {
        let mut n = c.get();
        if engine {
            n.engine += 1;
            n.engine_bytes += bytes as u64;
        } else {
            n.ours += 1;
            n.ours_bytes += bytes as u64;
        }
        n.live += live;
        c.set(n);
    });
}

fn freed(bytes: usize) {
    let _ = COUNTS.try_with(|c| {
        let mut n = c.get();
        n.live -= bytes as i64;
        c.set(n);
    });
}

// SAFETY: every call is forwarded to the system allocator unchanged, with
// the caller's layout and pointer; counting touches only const-initialised
// thread locals (`Cell`s of plain integers), which never allocate, so the
// allocator never re-enters itself.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size(), layout.size() as i64);
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count(layout.size(), layout.size() as i64);
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size, new_size as i64 - layout.size() as i64);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        freed(layout.size());
        unsafe { System.dealloc(ptr, layout) }
    }
}
