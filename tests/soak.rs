//! Soak: 100 000 ticks of the whole loop (the vehicle-side sender, the
//! [`statedrive::Runtime`]'s RX checks, control core with a scripted
//! policy, guard, TX schedule and encoding, and candump formatting of every
//! frame) allocate nothing in our code after warm-up, the heap does not
//! grow, and the process takes no new page faults (getrusage).
//!
//! The warm-up is one whole cycle of the script (a driver override and the
//! re-engagement after it), so every path of the loop has run once before
//! counting starts. Under qemu-user (the aarch64 run) the first run of a
//! path translates it into the emulator's code buffer, a page fault the
//! native process never takes; a warm-up that skipped the override path
//! counted that one translation as the tick's. Even warmed, the emulator
//! takes faults of its own now and then (a translation-buffer flush and
//! retranslation, its own allocator): getrusage counts the qemu process, not
//! our code, so under emulation the fault count is printed and only the
//! allocation and heap checks (counted inside the guest, exact) are
//! asserted. The native run of this same test asserts all three.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use statedrive::control::guard::Mode;
use statedrive::model::policy::{PolicyInput, PolicyOutput, ScriptedPolicy};
use statedrive_can::candump;
use support::counting::{Counting, assert_installed, counts};
use support::lockstep::{Event, Lockstep};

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
    const WARMUP: u64 = 10_000;
    const TICKS: u64 = WARMUP + 100_000;
    const TICK_US: u64 = 50_000;
    assert_installed();
    let policy = ScriptedPolicy::new(script as fn(&PolicyInput<'_>) -> PolicyOutput);
    let mut r = Lockstep::new(policy, TICK_US);
    r.engage = true;
    let mut line = heapless::String::<96>::new();
    let mut engaged_ticks = 0u64;
    let mut transitions = 0u64;
    let mut lines = 0u64;
    let mut measured = None;
    let mut faults_at_start = 0u64;
    for tick in 0..TICKS {
        if tick == WARMUP {
            // Warm-up done: count from here.
            measured = Some(counts());
            faults_at_start = statedrive::io::rt::minor_page_faults();
        }
        // The driver brakes for a moment every 10 000 ticks: disengage, re-engage.
        r.signals.brake_pedal = tick % 10_000 == 5_000;
        r.signals.speed = 5.0 + 4.5 * ((tick as f64) * 0.01).sin();
        let until = tick * TICK_US;
        r.run_until(until, |t, e| {
            let f = match e {
                Event::Vehicle(f) => Some(*f),
                Event::Poll(p) => {
                    if let Some(out) = p.tick {
                        engaged_ticks += u64::from(out.guard.mode == Mode::Engaged);
                        transitions += u64::from(out.guard.transition.is_some());
                    }
                    for f in &p.tx {
                        line.clear();
                        candump::write_frame(&mut line, f, t, "vcan0").unwrap();
                        lines += 1;
                    }
                    None
                }
            };
            if let Some(f) = f {
                line.clear();
                candump::write_frame(&mut line, &f, t, "vcan0").unwrap();
                lines += 1;
            }
        });
    }
    let page_faults = statedrive::io::rt::minor_page_faults() - faults_at_start;
    let (start, end) = (measured.unwrap(), counts());
    let allocations = (end.ours + end.engine) - (start.ours + start.engine);
    let growth = end.live - start.live;
    let ticks = r.rt.controller().ticks;
    println!(
        "soak: {} ticks counted, {allocations} allocations, heap growth {growth} bytes, \
         {page_faults} new page faults, {engaged_ticks} engaged ticks, {transitions} transitions, \
         {lines} candump lines",
        ticks - WARMUP
    );
    assert_eq!(allocations, 0, "our code allocated on the tick");
    assert_eq!(growth, 0, "the heap grew");
    if !support::emulated() {
        assert_eq!(page_faults, 0, "steady state took new page faults");
    }
    assert_eq!(ticks, TICKS, "one tick per camera frame");
    assert!(
        engaged_ticks > TICKS / 2,
        "the loop should mostly drive: {engaged_ticks}"
    );
    assert!(
        transitions >= 20,
        "overrides and re-engagements happened: {transitions}"
    );
}
