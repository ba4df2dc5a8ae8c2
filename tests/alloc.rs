//! Memory: after warm-up, the runtime's own code allocates nothing per frame,
//! and tract's allocations per frame are constant over 1000 frames (100 under emulation).
//!
//! A counting global allocator attributes every allocation on this thread
//! either to tract (between the policy's engine-hook calls, which bracket
//! each `SimpleState::run`) or to our code (everything else: preprocessing,
//! input writes, output copies, the policy's own bookkeeping).
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use statedrive::model::contract::Command;
use statedrive::model::fast_ops::FastOps;
use statedrive::model::policy::{Policy, PolicyInput, PolicyOutput, VehicleState};
use statedrive::model::tract_policy::TractPolicy;
use support::counting::{self, Counting, assert_installed, counts};
use support::{Rgb, bundle, episode};

#[global_allocator]
static ALLOC: Counting = Counting;

/// With statedrive's ops and with tract's own: ours allocate nothing on
/// the tick (in place), so the plan with them allocates no more.
#[test]
fn steady_state_allocations() {
    assert_installed();
    let stock = per_frame(FastOps::NONE);
    let ours = per_frame(FastOps::ALL);
    assert!(
        ours.0 <= stock.0 && ours.1 <= stock.1,
        "statedrive's ops added allocations: {ours:?} against tract's ops {stock:?}"
    );
    println!(
        "tract's allocations per frame (count, bytes): {ours:?} with statedrive's ops, \
         {stock:?} with tract's own"
    );
}

/// statedrive's ops themselves allocate nothing per frame: every node of
/// every part's plan evaluated under a counter, after a warm-up, through
/// one session per part as the policy runs them.
#[test]
fn statedrive_ops_allocate_nothing_per_frame() {
    use statedrive::model::bundle::Bundle;
    use tract_onnx::prelude::*;
    assert_installed();
    let b = Bundle::open(bundle()).unwrap();
    let plans = b.plan().unwrap();
    let mut ours_seen = 0;
    for part in plans.all() {
        let mut state = TypedSimpleState::new(&part.plan).unwrap();
        let inputs: TVec<TValue> = part
            .plan
            .model()
            .input_outlets()
            .unwrap()
            .iter()
            .map(|o| {
                let fact = part.plan.model().outlet_fact(*o).unwrap();
                let shape = fact.shape.as_concrete().unwrap().to_vec();
                Tensor::zero::<f32>(&shape).unwrap().into_tvalue()
            })
            .collect();
        for _ in 0..3 {
            state.run(inputs.clone()).unwrap();
        }
        let mut per_op: Vec<(String, u64)> = vec![];
        state
            .run_plan_with_eval(inputs.clone(), |ctx, st, node, input| {
                let before = counts();
                let out = tract_onnx::tract_core::plan::eval(ctx, st, node, input);
                let after = counts();
                let n = (after.ours + after.engine) - (before.ours + before.engine);
                per_op.push((node.op().name().to_string(), n));
                out
            })
            .unwrap();
        for (op, n) in &per_op {
            if op.starts_with("Statedrive") {
                ours_seen += 1;
                assert_eq!(*n, 0, "{}: {op} allocated {n} times in a frame", part.path);
            }
        }
    }
    assert!(ours_seen > 0, "no statedrive op in the plans");
    println!("statedrive's ops: {ours_seen} nodes over the parts, 0 allocations per frame");
}

/// Tract's allocations per frame, checked constant, with `ops`; asserts
/// our code allocates nothing.
fn per_frame(ops: FastOps) -> (u64, u64) {
    let rgb = Rgb::load(&episode().join("CentralRGB_00020.png")).unwrap();
    let (_, policy) = TractPolicy::load_with(bundle(), rgb.width, rgb.height, ops).unwrap();
    let mut policy = policy.with_engine_hook(counting::engine);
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
        let before = counts();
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
        let now = counts();
        let ours = (now.ours - before.ours, now.ours_bytes - before.ours_bytes);
        let engine = (
            now.engine - before.engine,
            now.engine_bytes - before.engine_bytes,
        );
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
        "ops {}: per frame over {frames} frames (4 commands, CCM included): our code 0 allocations; \
         tract {} allocations, {} bytes",
        ops.name(),
        first.0,
        first.1
    );
    first
}
