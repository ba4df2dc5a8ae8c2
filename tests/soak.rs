//! Soak: 100 000 ticks of the whole loop (RX path, control core with a
//! scripted policy, guard, TX encoding and candump formatting) allocate
//! nothing in our code after warm-up, the heap does not grow, and the
//! process takes no new page faults (getrusage).

mod support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::fmt::Write as _;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};

use statedrive::can_io::{RxStore, Status, TxEncoder};
use statedrive::clock::{ManualClock, now_us};
use statedrive::config::VehicleConfig;
use statedrive::control::{Controller, TickInput};
use statedrive::guard::Mode;
use statedrive::policy::{PolicyInput, PolicyOutput, ScriptedPolicy};
use statedrive::preprocess::Frame;
use statedrive_can::candump::{LogFrame, write_line};
use support::bus::Vehicle;

struct Counting;
static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static LIVE: AtomicI64 = AtomicI64::new(0);

// SAFETY: forwards to the system allocator; the counters are atomics.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        LIVE.fetch_add(layout.size() as i64, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        LIVE.fetch_add(new_size as i64 - layout.size() as i64, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size() as i64, Ordering::Relaxed);
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn script(input: &PolicyInput<'_>) -> PolicyOutput {
    // Outputs that move with the state, so every shaping path runs.
    let s = input.state;
    PolicyOutput {
        stop: [if s.speed > 8.0 { 0.9 } else { 0.1 }, 0.0, 0.0],
        steer: (s.speed * 0.37).sin(),
        throttle: if s.speed < 6.0 { 0.7 } else { 0.1 },
        brake: if s.speed > 9.0 { 0.6 } else { 0.02 },
        ..PolicyOutput::default()
    }
}

#[test]
fn a_hundred_thousand_ticks_allocate_nothing() {
    const TICKS: u64 = 100_000;
    const TICK_US: u64 = 50_000;
    let mut vehicle = Vehicle::new();
    let mut rx = RxStore::new(vehicle.db.clone(), vehicle.map.clone());
    let policy = ScriptedPolicy::new(script as fn(&PolicyInput<'_>) -> PolicyOutput);
    let mut ctl = Controller::new(policy, VehicleConfig::default(), &rx);
    let mut tx = TxEncoder::new();
    let clock = ManualClock::at(0);
    let pixels = vec![7u8; 8 * 6 * 3];
    let mut line = heapless::String::<96>::new();
    let (db, map) = (vehicle.db.clone(), vehicle.map.clone());
    let mut engaged_ticks = 0u64;
    let mut transitions = 0u64;
    let mut measured = (0u64, 0i64);
    let mut faults_at_start = 0u64;
    for tick in 0..TICKS {
        if tick == 1_000 {
            // Warm-up done: count from here.
            measured = (
                ALLOCATIONS.load(Ordering::Relaxed),
                LIVE.load(Ordering::Relaxed),
            );
            faults_at_start = statedrive::rt::minor_page_faults();
        }
        let now = now_us(&clock);
        // The driver brakes for a moment every 10 000 ticks: disengage, re-engage.
        vehicle.brake_pedal = tick % 10_000 == 5_000;
        vehicle.speed = 5.0 + 4.5 * ((tick as f64) * 0.01).sin();
        vehicle.send_all(&mut rx, now);
        let input = TickInput {
            frame: Frame {
                width: 8,
                height: 6,
                rgb: &pixels,
            },
            frame_seq: tick,
            frame_at_us: now,
            engage_request: true,
            io_faults: statedrive::guard::Faults::NONE,
        };
        let out = ctl.step(&rx, &input, now);
        ctl.finish_tick(0);
        engaged_ticks += u64::from(out.guard.mode == Mode::Engaged);
        transitions += u64::from(out.guard.transition.is_some());
        let status = Status::new(out.guard.mode, out.guard.faults, 0.0, ctl.deadline_misses);
        for f in [
            tx.drive(&db, &map, &out.guard.command),
            tx.status(&db, &map, &status),
        ]
        .into_iter()
        .flatten()
        {
            line.clear();
            let lf = LogFrame {
                seconds: now / 1_000_000,
                micros: (now % 1_000_000) as u32,
                interface: "vcan0",
                id: f.id,
                extended: f.extended,
                remote: false,
                len: f.len,
                data: f.data,
            };
            write_line(&mut line, &lf).unwrap();
        }
        clock.advance(TICK_US);
    }
    let page_faults = statedrive::rt::minor_page_faults() - faults_at_start;
    let allocations = ALLOCATIONS.load(Ordering::Relaxed) - measured.0;
    let growth = LIVE.load(Ordering::Relaxed) - measured.1;
    println!(
        "soak: {} ticks counted, {allocations} allocations, heap growth {growth} bytes, \
         {page_faults} new page faults, {engaged_ticks} engaged ticks, {transitions} transitions",
        TICKS - 1_000
    );
    assert_eq!(allocations, 0, "our code allocated on the tick");
    assert_eq!(growth, 0, "the heap grew");
    assert_eq!(page_faults, 0, "steady state took new page faults");
    assert!(
        engaged_ticks > TICKS / 2,
        "the loop should mostly drive: {engaged_ticks}"
    );
    assert!(
        transitions >= 20,
        "overrides and re-engagements happened: {transitions}"
    );
    let _ = write!(line, "");
}
