//! Memory: after warm-up, the runtime's own code allocates nothing per frame,
//! and tract's allocations per frame are constant over 1000 frames (100 under emulation).
//!
//! A counting global allocator attributes every allocation on this thread
//! either to tract (between the policy's engine-hook calls, which bracket
//! each `SimpleState::run`) or to our code (everything else: preprocessing,
//! input writes, output copies, the policy's own bookkeeping).

mod support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use statedrive::bundle::Bundle;
use statedrive::contract::Command;
use statedrive::policy::{Policy, PolicyInput, PolicyOutput, VehicleState};
use statedrive::tract_policy::TractPolicy;
use support::{Rgb, bundle, episode};

struct Counting;

thread_local! {
    static IN_ENGINE: Cell<bool> = const { Cell::new(false) };
    static OURS: Cell<(u64, u64)> = const { Cell::new((0, 0)) };
    static ENGINE: Cell<(u64, u64)> = const { Cell::new((0, 0)) };
}

fn count(bytes: usize) {
    // `try_with`: the allocator may run while thread locals are torn down.
    let engine = IN_ENGINE.try_with(Cell::get).unwrap_or(false);
    let cell = if engine { &ENGINE } else { &OURS };
    let _ = cell.try_with(|c| {
        let (n, b) = c.get();
        c.set((n + 1, b + bytes as u64));
    });
}

// SAFETY: forwards every call to the system allocator unchanged; counting
// touches only const-initialised thread locals, which never allocate.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        count(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn engine_hook(entering: bool) {
    IN_ENGINE.with(|c| c.set(entering));
}

fn reset() {
    OURS.with(|c| c.set((0, 0)));
    ENGINE.with(|c| c.set((0, 0)));
}

#[test]
fn steady_state_allocations() {
    let b = Bundle::open(bundle()).unwrap();
    let plans = b.plan().unwrap();
    let rgb = Rgb::load(&episode().join("CentralRGB_00020.png"));
    let mut policy = TractPolicy::new(&plans, &b.manifest().preprocessing, rgb.width, rgb.height)
        .unwrap()
        .with_engine_hook(engine_hook);
    let mut out = PolicyOutput::default();
    let mut state = VehicleState {
        speed: 5.0,
        steer: 0.0,
        throttle: 0.3,
        brake: 0.0,
    };
    // Warm-up: every branch once, so no first-run initialisation is counted.
    for command in Command::ALL {
        for _ in 0..3 {
            let input = PolicyInput {
                frame: rgb.frame(),
                state,
                command,
            };
            policy.step(&input, &mut out).unwrap();
            policy
                .next_speed(out.steer, out.throttle, out.brake, 5.0)
                .unwrap();
        }
    }
    let frames = support::iterations(1000, 100);
    let mut per_frame = Vec::with_capacity(frames);
    for frame in 0..frames {
        let command = Command::ALL[frame * Command::ALL.len() / frames];
        reset();
        let input = PolicyInput {
            frame: rgb.frame(),
            state,
            command,
        };
        policy.step(&input, &mut out).unwrap();
        let next = policy
            .next_speed(out.steer, out.throttle, out.brake, state.speed)
            .unwrap();
        // Feed the outputs back as the next state, as the control loop does.
        state = VehicleState {
            speed: next.clamp(0.0, 10.0),
            steer: out.steer,
            throttle: out.throttle,
            brake: out.brake,
        };
        let ours = OURS.with(Cell::get);
        let engine = ENGINE.with(Cell::get);
        assert_eq!(
            ours,
            (0, 0),
            "frame {frame}: our code allocated {ours:?} (count, bytes)"
        );
        per_frame.push(engine);
    }
    let first = per_frame[0];
    for (i, e) in per_frame.iter().enumerate() {
        assert_eq!(
            *e, first,
            "frame {i}: tract allocated {e:?}, frame 0 {first:?}"
        );
    }
    assert!(
        first.0 > 0,
        "the engine hook saw no tract allocation: is it wired?"
    );
    println!(
        "per frame over {frames} frames (4 commands, CCM included): our code 0 allocations; \
         tract {} allocations, {} bytes",
        first.0, first.1
    );
}
