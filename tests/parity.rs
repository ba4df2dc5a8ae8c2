//! Parity: the runtime's outputs against onnxruntime's (`statedrive-export
//! reference`) on the same bundle, for all four commands, several images
//! (full-size frames through the crop and resize, noise at other camera
//! sizes) and several states, on a seed-11 bundle and on the shipped model
//! (`runtime/reference`). Every output within 1e-4; the preprocessed
//! input within 1/255 of the Python implementation.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use serde_json::Value;
use statedrive::model::bundle::Bundle;
use statedrive::model::contract::Command;
use statedrive::model::policy::{Policy, PolicyInput, PolicyOutput, VehicleState};
use statedrive::model::tract_policy::TractPolicy;
use support::{Rgb, bundle, episode, export, max_abs_diff, scratch};

const TOLERANCE: f64 = 1e-4;

/// The test images, written once per test binary (the tests run in
/// parallel and share them).
fn images() -> &'static [PathBuf] {
    static IMAGES: OnceLock<Vec<PathBuf>> = OnceLock::new();
    IMAGES.get_or_init(write_images)
}

fn write_images() -> Vec<PathBuf> {
    let dir = scratch().join("images");
    std::fs::create_dir_all(&dir).unwrap();
    let mut out = vec![
        episode().join("CentralRGB_00005.png"),
        episode().join("CentralRGB_00030.png"),
    ];
    for (name, w, h, seed) in [
        ("noise_800x600.png", 800, 600, 1),
        ("noise_640x480.png", 640, 480, 2),
        ("noise_1280x720.png", 1280, 720, 3),
    ] {
        let path = dir.join(name);
        support::save_png(&support::noise(w, h, seed), &path);
        out.push(path);
    }
    out
}

const STATES: [VehicleState; 3] = [
    VehicleState {
        speed: 0.0,
        steer: 0.0,
        throttle: 0.0,
        brake: 1.0,
    },
    VehicleState {
        speed: 4.5,
        steer: -0.3,
        throttle: 0.6,
        brake: 0.0,
    },
    VehicleState {
        speed: 9.7,
        steer: 0.8,
        throttle: 0.1,
        brake: 0.2,
    },
];

fn floats(v: &Value, key: &str) -> Vec<f64> {
    v[key]
        .as_array()
        .unwrap_or_else(|| panic!("reference has no list {key}"))
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

#[test]
fn runtime_matches_onnxruntime_on_every_output() {
    parity(bundle(), "requests.jsonl");
}

/// The shipped model too: trained weights have other ranges than an init
/// seed's (saturated sigmoids, peaked attention).
#[test]
fn the_shipped_model_matches_onnxruntime_on_every_output() {
    let reference = Path::new(env!("CARGO_MANIFEST_DIR")).join("reference");
    parity(&reference, "requests-reference.jsonl");
}

fn parity(bundle: &Path, requests_file: &str) {
    let images = images();
    // One exporter call answers every (image, command, state).
    let mut requests = String::new();
    let mut keys = Vec::new();
    for image in images {
        for command in Command::ALL {
            for (si, s) in STATES.iter().enumerate() {
                requests.push_str(
                    &serde_json::json!({
                        "image": image,
                        "command": command.name(),
                        "state": s.to_array(),
                    })
                    .to_string(),
                );
                requests.push('\n');
                keys.push((image.clone(), command, si));
            }
        }
    }
    let req_path = scratch().join(requests_file);
    std::fs::write(&req_path, requests).unwrap();
    let out = export(&[
        "reference",
        "--bundle",
        bundle.to_str().unwrap(),
        "--requests",
        req_path.to_str().unwrap(),
        "--with-input",
    ]);
    let refs: Vec<Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(refs.len(), keys.len());

    let b = Bundle::open(bundle).expect("bundle");
    let plans = b.plan().expect("plans");
    let mut policies: HashMap<PathBuf, (Rgb, TractPolicy)> = HashMap::new();
    for image in images {
        let rgb = Rgb::load(image).unwrap();
        let policy =
            TractPolicy::new(&plans, &b.manifest().preprocessing, rgb.width, rgb.height).unwrap();
        policies.insert(image.clone(), (rgb, policy));
    }

    let mut worst: HashMap<&str, f64> = HashMap::new();
    let mut note = |name: &'static str, d: f64| {
        let w = worst.entry(name).or_insert(0.0);
        *w = w.max(d);
    };
    // Interleave commands on the same policy: a switch must cost nothing but
    // running the other branch, and never leak state between branches.
    for ((image, command, si), r) in keys.iter().zip(&refs) {
        let (rgb, policy) = policies.get_mut(image).unwrap();
        let mut out = PolicyOutput::default();
        let input = PolicyInput {
            frame: rgb.frame(),
            state: STATES[*si],
            command: *command,
        };
        policy.step(&input, &mut out).unwrap();
        let ctx = format!("{} {command} state {si}", image.display());
        let d_input = max_abs_diff(policy.input_image(), &floats(r, "input"));
        assert!(d_input <= 1.0 / 255.0, "{ctx}: input differs by {d_input}");
        note("input", d_input);
        let checks: [(&'static str, Vec<f32>, Vec<f64>); 6] = [
            ("stop", out.stop.to_vec(), floats(r, "stop")),
            ("steer", vec![out.steer], vec![r["steer"].as_f64().unwrap()]),
            (
                "throttle",
                vec![out.throttle],
                vec![r["throttle"].as_f64().unwrap()],
            ),
            ("brake", vec![out.brake], vec![r["brake"].as_f64().unwrap()]),
            (
                "attention1",
                out.attention1.to_vec(),
                floats(r, "attention1"),
            ),
            (
                "attention2",
                out.attention2.to_vec(),
                floats(r, "attention2"),
            ),
        ];
        for (name, got, want) in checks {
            let d = max_abs_diff(&got, &want);
            assert!(d <= TOLERANCE, "{ctx}: {name} differs by {d}");
            note(name, d);
        }
        let next = policy
            .next_speed(out.steer, out.throttle, out.brake, STATES[*si].speed)
            .unwrap();
        let d = (f64::from(next) - r["ccm_next_speed"].as_f64().unwrap()).abs();
        assert!(d <= TOLERANCE, "{ctx}: ccm_next_speed differs by {d}");
        note("ccm_next_speed", d);
    }
    let mut names: Vec<_> = worst.into_iter().collect();
    names.sort_by(|a, b| a.0.cmp(b.0));
    println!(
        "parity of {} over {} cases, max abs diff per output: {names:?}",
        bundle.display(),
        keys.len()
    );
}

#[test]
fn infer_prints_the_reference_field_names() {
    let image = episode().join("CentralRGB_00012.png");
    let out = support::statedrive()
        .args(["infer", "--bundle", bundle().to_str().unwrap(), "--image"])
        .arg(&image)
        .args([
            "--command",
            "right",
            "--speed",
            "3.2",
            "--steer",
            "-0.1",
            "--throttle",
            "0.4",
            "--brake",
            "0",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: Value = serde_json::from_slice(&out.stdout).unwrap();
    let want: Value = serde_json::from_str(&export(&[
        "reference",
        "--bundle",
        bundle().to_str().unwrap(),
        "--image",
        image.to_str().unwrap(),
        "--command",
        "right",
        "--state",
        "3.2,-0.1,0.4,0",
    ]))
    .unwrap();
    for key in ["stop", "attention1", "attention2"] {
        assert!(
            max_abs_diff(
                &floats(&got, key)
                    .iter()
                    .map(|&v| v as f32)
                    .collect::<Vec<_>>(),
                &floats(&want, key)
            ) <= TOLERANCE
        );
    }
    for key in ["steer", "throttle", "brake", "ccm_next_speed"] {
        let d = (got[key].as_f64().unwrap() - want[key].as_f64().unwrap()).abs();
        assert!(d <= TOLERANCE, "{key} differs by {d}");
    }
    for part in ["preprocess", "backbone", "stage1", "stage2", "total"] {
        assert!(
            got["timings_us"][part].as_f64().unwrap() > 0.0,
            "{part} not timed"
        );
    }
    assert_eq!(got["command"], "right");
    assert_eq!(got["code"], 4);
}

#[test]
fn the_kernel_report_names_the_isa_and_a_matmul_kernel_for_every_part() {
    let opened = Bundle::open(bundle()).unwrap();
    let plans = opened.plan().unwrap();
    let k = plans.kernels();
    let arch = std::env::consts::ARCH;
    assert!(k.isa.starts_with(arch), "ISA {} on {arch}", k.isa);
    assert!(k.routines.iter().any(|(f, _)| f == "Sigmoid"), "{k:?}");
    assert_eq!(
        k.matmul.len(),
        2 + 2 * opened.manifest().branch_commands().count()
    );
    for (part, mmm) in &k.matmul {
        assert!(!mmm.is_empty(), "{part}: no matmul kernel");
    }
    // The backbone's convolutions are statedrive's own.
    assert!(
        k.matmul[0]
            .1
            .iter()
            .any(|(name, n)| name.starts_with("statedrive_conv_") && *n == 1),
        "{:?}",
        k.matmul[0]
    );
    // So are the stages' linear layers and attention cores.
    let stage = k
        .matmul
        .iter()
        .find(|(p, _)| p.ends_with("stage2.onnx"))
        .unwrap();
    for kernel in ["statedrive_linear_", "statedrive_attention_"] {
        assert!(
            stage.1.iter().any(|(name, _)| name.starts_with(kernel)),
            "{stage:?}"
        );
    }
    let out = support::statedrive()
        .args(["check-bundle", "--kernels"])
        .arg(bundle())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.contains(&format!("ISA {}", k.isa)), "{text}");
    assert!(text.contains("matmul backbone.onnx: "), "{text}");
}

#[test]
fn profiling_times_every_node_and_changes_no_output() {
    let b = Bundle::open(bundle()).unwrap();
    let plans = b.plan().unwrap();
    let rgb = support::noise(800, 600, 9);
    let frame = rgb.frame();
    let new = || TractPolicy::new(&plans, &b.manifest().preprocessing, 800, 600).unwrap();
    let (mut plain, mut profiled) = (new(), new());
    profiled.enable_profiling();
    let input = PolicyInput {
        frame,
        state: STATES[1],
        command: Command::Left,
    };
    let (mut a, mut p) = (PolicyOutput::default(), PolicyOutput::default());
    for _ in 0..3 {
        plain.step(&input, &mut a).unwrap();
        profiled.step(&input, &mut p).unwrap();
    }
    // Bit for bit: the profile only wraps each node's evaluation.
    assert_eq!(
        (a.steer, a.throttle, a.brake),
        (p.steer, p.throttle, p.brake)
    );
    assert_eq!(a.attention2, p.attention2);
    let profiles = profiled.profiles();
    let paths: Vec<&str> = profiles.iter().map(|p| p.path.as_str()).collect();
    assert_eq!(
        paths,
        ["backbone.onnx", "left/stage1.onnx", "left/stage2.onnx"]
    );
    for part in profiles {
        assert_eq!(part.runs(), 3, "{}", part.path);
        let medians = part.medians();
        assert_eq!(medians.len(), part.nodes.len());
        assert!(medians.iter().all(|(_, t)| *t >= 0.0));
        assert!(
            medians.windows(2).all(|w| w[0].1 >= w[1].1),
            "slowest first"
        );
        // Every stage's products run in tract's optimised matmul, the
        // backbone's convolutions in statedrive's.
        let product = if part.path == "backbone.onnx" {
            "StatedriveConv"
        } else {
            "OptMatMul"
        };
        assert!(
            medians.iter().any(|(n, t)| n.op == product && *t > 0.0),
            "{}",
            part.path
        );
    }
    // The command line: each part's header with the shares, then its nodes.
    let out = support::statedrive()
        .args([
            "bench",
            "--profile",
            "--top",
            "3",
            "--frames",
            "2",
            "--warmup",
            "1",
        ])
        .arg("--bundle")
        .arg(bundle())
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for part in [
        "backbone.onnx",
        "follow_lane/stage1.onnx",
        "follow_lane/stage2.onnx",
    ] {
        assert!(text.contains(&format!("== {part}: ")), "{text}");
    }
    assert!(
        text.contains("matmul ") && text.contains("StatedriveConv"),
        "{text}"
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("fixed heap of 256 MiB"));
}

/// Loading reports every part's planning and first run, and the first run
/// happened at load: each part's warm-up time is recorded.
#[test]
fn load_times_every_part_and_warms_it_up() {
    let (bundle, policy) = TractPolicy::load(bundle(), 800, 600).unwrap();
    let s = policy.startup();
    assert_eq!(s.parts.len(), bundle.parts().count());
    for p in &s.parts {
        assert!(p.plan.total() > std::time::Duration::ZERO, "{}", p.path);
        assert!(
            p.warm_up > std::time::Duration::ZERO,
            "{} not warmed up",
            p.path
        );
    }
    assert!(s.total() >= s.plan().total() + s.warm_up());
}

/// tract's products on a pool of two threads give the outputs one thread
/// gives (a thread-local executor: the other tests keep one thread).
#[test]
fn two_threads_give_the_outputs_of_one() {
    use tract_linalg::multithread::{Executor, multithread_tract_scope};
    let rgb = Rgb::load(&episode().join("CentralRGB_00020.png")).unwrap();
    let (_, mut policy) = TractPolicy::load(bundle(), rgb.width, rgb.height).unwrap();
    let input = PolicyInput {
        frame: rgb.frame(),
        state: VehicleState {
            speed: 4.0,
            steer: 0.1,
            throttle: 0.2,
            brake: 0.0,
        },
        command: Command::Left,
    };
    let mut one = PolicyOutput::default();
    policy.step(&input, &mut one).unwrap();
    let mut two = PolicyOutput::default();
    multithread_tract_scope(Executor::multithread(2), || policy.step(&input, &mut two)).unwrap();
    let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-6);
    assert!(close(
        &[one.steer, one.throttle, one.brake],
        &[two.steer, two.throttle, two.brake]
    ));
    assert!(close(&one.stop, &two.stop));
    assert!(close(&one.attention1, &two.attention1) && close(&one.attention2, &two.attention2));
}
