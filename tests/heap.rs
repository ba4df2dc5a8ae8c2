//! The fixed heap with the real policy: after warm-up, tract's per-frame
//! allocations come from the TLSF region, the process takes no new page
//! faults and the heap does not grow, over 300 frames (40 under emulation).
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use statedrive::io::heap::FixedHeap;
use statedrive::model::contract::Command;
use statedrive::model::policy::{Policy, PolicyInput, PolicyOutput, VehicleState};
use statedrive::model::tract_policy::TractPolicy;
use support::{Rgb, bundle, episode};

#[global_allocator]
static HEAP: FixedHeap = FixedHeap::new();

#[test]
fn steady_state_takes_no_page_faults_and_no_heap_growth() {
    // Everything the test harness and the loader allocate before this comes
    // from the system; from here on, from the region.
    HEAP.reserve(128).unwrap();
    let rgb = Rgb::load(&episode().join("CentralRGB_00010.png")).unwrap();
    let (_, mut policy) = TractPolicy::load(bundle(), rgb.width, rgb.height).unwrap();
    let mut out = PolicyOutput::default();
    let mut step = |command, speed| {
        let input = PolicyInput {
            frame: rgb.frame(),
            state: VehicleState {
                speed,
                steer: 0.0,
                throttle: 0.2,
                brake: 0.0,
            },
            command,
        };
        policy.step(&input, &mut out).unwrap();
        policy
            .next_speed(out.steer, out.throttle, out.brake, speed)
            .unwrap();
    };
    for command in Command::ALL {
        for _ in 0..5 {
            step(command, 3.0);
        }
    }
    let faults0 = statedrive::io::rt::minor_page_faults();
    let in_use0 = HEAP.in_use();
    let frames = support::iterations(300, 40);
    for i in 0..frames {
        step(Command::ALL[i % 4], (i % 10) as f32);
        assert_eq!(HEAP.in_use(), in_use0, "frame {i}: the heap grew or shrank");
    }
    let faults = statedrive::io::rt::minor_page_faults() - faults0;
    println!(
        "fixed heap: {} KiB in use between frames, peak {} KiB, {} overflow(s), {faults} new page faults over {frames} frames",
        in_use0 >> 10,
        HEAP.peak() >> 10,
        HEAP.overflows()
    );
    assert_eq!(HEAP.overflows(), 0, "the 128 MiB region was too small");
    // Under qemu-user, getrusage counts the emulator's page faults too (its
    // translation cache grows as it meets code): 2 over 40 frames were seen
    // there with the heap constant. The heap checks above hold everywhere;
    // the page-fault count is this machine's property only natively.
    if !support::emulated() {
        assert_eq!(faults, 0, "steady state took new page faults");
    }
}
