//! Bad bundles: parts that are not regular files inside the bundle, parts
//! larger than declared, graphs that compute another shape than they
//! declare, preprocessing fields no hash covers, type errors, and the
//! error line itself (printed once, naming the field).

use std::path::Path;
use std::time::Duration;

use crate::support::{self, check_bundle, copy_bundle, edit_manifest, rehash};

/// Run a Python snippet with the exporter's interpreter (it has `onnx`).
fn python(script: &str, args: &[&Path]) {
    let py = std::env::var_os("STATEDRIVE_PYTHON")
        .expect("STATEDRIVE_PYTHON is not set: run scripts/test.sh");
    let out = std::process::Command::new(py)
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Check the bundle, which must be refused within `limit`, with one error
/// line containing every `wants`.
fn refused(dir: &Path, limit: Duration, wants: &[&str]) -> String {
    crate::refused_within(
        support::statedrive().arg("check-bundle").arg(dir),
        limit,
        wants,
    )
}

#[test]
fn a_ccm_that_computes_another_shape_than_it_declares_is_refused() {
    // The graph declares next_speed [1, 1] but computes [1, 4] from its
    // [1, 4] input: the declared I/O matches the contract, the graph does not.
    let dir = copy_bundle("bad-ccm-shape");
    python(
        "import sys, onnx\n\
         from onnx import helper, TensorProto as T\n\
         i = helper.make_tensor_value_info('ccm_input', T.FLOAT, [1, 4])\n\
         o = helper.make_tensor_value_info('next_speed', T.FLOAT, [1, 1])\n\
         n = helper.make_node('Relu', ['ccm_input'], ['next_speed'])\n\
         g = helper.make_graph([n], 'ccm', [i], [o])\n\
         onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid('', 18)]), sys.argv[1])\n",
        &[&dir.join("ccm.onnx")],
    );
    rehash(&dir, "ccm.onnx");
    refused(
        &dir,
        Duration::from_secs(60),
        &[
            "ccm.onnx",
            "outputs as computed",
            "[1, 4]",
            "next_speed [1, 1]",
        ],
    );
}

#[test]
fn a_part_that_is_a_link_to_a_fifo_is_refused_at_once() {
    let dir = copy_bundle("part-fifo");
    let fifo = dir.join("fifo");
    support::mkfifo(&fifo);
    std::fs::remove_file(dir.join("ccm.onnx")).unwrap();
    std::os::unix::fs::symlink(&fifo, dir.join("ccm.onnx")).unwrap();
    refused(
        &dir,
        Duration::from_secs(20),
        &["ccm.onnx", "not a regular file (a FIFO)"],
    );
}

#[test]
fn a_part_that_is_dev_zero_is_refused_without_reading_it() {
    let dir = copy_bundle("part-dev-zero");
    std::fs::remove_file(dir.join("ccm.onnx")).unwrap();
    std::os::unix::fs::symlink("/dev/zero", dir.join("ccm.onnx")).unwrap();
    refused(
        &dir,
        Duration::from_secs(20),
        &[
            "ccm.onnx",
            "resolves to /dev/zero, outside the bundle folder",
        ],
    );
}

#[test]
fn a_huge_sparse_part_is_refused_by_its_size_before_it_is_read() {
    let dir = copy_bundle("part-sparse");
    let f = std::fs::OpenOptions::new()
        .write(true)
        .open(dir.join("ccm.onnx"))
        .unwrap();
    f.set_len(2 << 30).unwrap();
    refused(
        &dir,
        Duration::from_secs(20),
        &[
            "ccm.onnx",
            "2147483648 bytes, more than the 536870912 bytes",
        ],
    );
}

#[test]
fn a_part_that_is_larger_than_declared_is_refused_before_it_is_read() {
    let dir = copy_bundle("part-grown");
    let path = dir.join("ccm.onnx");
    let len = std::fs::metadata(&path).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(len + 100 * 1024 * 1024)
        .unwrap();
    refused(
        &dir,
        Duration::from_secs(20),
        &[
            "ccm.onnx",
            &format!(
                "{} bytes, the manifest's field `bytes` says {len}",
                len + 100 * 1024 * 1024
            ),
        ],
    );
}

#[test]
fn a_part_linked_from_outside_the_bundle_is_refused() {
    let dir = copy_bundle("part-outside");
    let outside = support::scratch().join("outside-ccm.onnx");
    std::fs::rename(dir.join("ccm.onnx"), &outside).unwrap();
    std::os::unix::fs::symlink(&outside, dir.join("ccm.onnx")).unwrap();
    refused(
        &dir,
        Duration::from_secs(20),
        &["ccm.onnx", "outside the bundle folder"],
    );
}

#[test]
fn a_manifest_that_is_not_a_small_regular_file_is_refused() {
    let dir = copy_bundle("manifest-huge");
    std::fs::write(dir.join("manifest.json"), vec![b' '; 2 << 20]).unwrap();
    refused(
        &dir,
        Duration::from_secs(20),
        &[
            "manifest.json",
            "2097152 bytes, more than the 1048576 bytes",
        ],
    );
    let dir = copy_bundle("manifest-fifo");
    std::fs::remove_file(dir.join("manifest.json")).unwrap();
    support::mkfifo(&dir.join("manifest.json"));
    refused(&dir, Duration::from_secs(20), &["manifest.json", "a FIFO"]);
}

#[test]
fn preprocessing_fields_are_checked_by_value() {
    for (name, value, want) in [
        ("scale", serde_json::json!(1000.0), "only 1/255 is defined"),
        (
            "scale",
            serde_json::json!(0.5 / 255.0),
            "only 1/255 is defined",
        ),
        (
            "crop_box",
            serde_json::json!([0, 90, 900, 485]),
            "outside the reference size",
        ),
    ] {
        let dir = copy_bundle(&format!("pre-{name}"));
        edit_manifest(&dir, |m| m["preprocessing"][name] = value);
        refused(
            &dir,
            Duration::from_secs(20),
            &[&format!("preprocessing.{name}"), want],
        );
    }
}

#[test]
fn a_type_error_names_its_field_and_every_message_is_printed_once() {
    let dir = copy_bundle("type-error");
    edit_manifest(&dir, |m| m["model"]["dim"] = "sixty-four".into());
    let err = refused(
        &dir,
        Duration::from_secs(20),
        &["model.dim", "invalid type"],
    );
    // The message names the manifest once; before, the cause followed its
    // own text again.
    assert_eq!(err.matches("manifest.json").count(), 1, "{err}");
    let dir = copy_bundle("once");
    std::fs::remove_file(dir.join("ccm.onnx")).unwrap();
    let (ok, err) = check_bundle(&dir);
    assert!(!ok);
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
}

#[test]
fn a_model_that_outputs_nan_is_named_as_the_model_not_a_flag() {
    // Every weight of follow_lane's stage 2 becomes NaN; hashes made good.
    let dir = copy_bundle("nan-weights");
    let rel = "follow_lane/stage2.onnx";
    python(
        "import sys, onnx, numpy as np\n\
         from onnx import numpy_helper as nh\n\
         m = onnx.load(sys.argv[1])\n\
         for t in m.graph.initializer:\n\
         \x20   a = nh.to_array(t)\n\
         \x20   if a.dtype == np.float32:\n\
         \x20       t.CopyFrom(nh.from_array(np.full_like(a, np.nan), t.name))\n\
         onnx.save(m, sys.argv[1])\n",
        &[&dir.join(rel)],
    );
    rehash(&dir, rel);
    let img = support::scratch().join("nan-frame.png");
    support::save_png(&support::noise(80, 60, 3), &img);
    let out = support::statedrive()
        .args(["infer", "--bundle"])
        .arg(&dir)
        .arg("--image")
        .arg(&img)
        .args(["--command", "follow_lane", "--speed", "3", "--steer", "0"])
        .args(["--throttle", "0", "--brake", "0"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("the model's output"), "{err}");
    assert!(!err.contains("--steer"), "{err}");
}

#[test]
fn a_ccm_that_fails_at_run_time_is_a_fault_and_the_guard_never_engages() {
    use statedrive::control::guard::{Faults, Mode};
    use statedrive::model::contract::Command;
    use statedrive::model::policy::{
        Policy, PolicyError, PolicyInput, PolicyOutput, ScriptedPolicy,
    };

    /// A policy whose CCM always fails (as a graph computing another shape did).
    struct BrokenCcm<P>(P);
    impl<P: Policy> Policy for BrokenCcm<P> {
        fn step(&mut self, i: &PolicyInput<'_>, o: &mut PolicyOutput) -> Result<(), PolicyError> {
            self.0.step(i, o)
        }
        fn next_speed(&mut self, _: f32, _: f32, _: f32, _: f32) -> Result<f32, PolicyError> {
            Err(PolicyError::Engine {
                part: "ccm.onnx".into(),
                message: "output of 4 values, expected 1".into(),
            })
        }
        fn has_branch(&self, c: Command) -> bool {
            self.0.has_branch(c)
        }
    }
    let script = |_: &PolicyInput<'_>| PolicyOutput {
        throttle: 0.4,
        ..PolicyOutput::default()
    };
    /// The faults seen over two seconds asking to engage, and the mode.
    fn drive<P: Policy>(policy: P) -> (Faults, Mode) {
        let mut ls = support::lockstep::Lockstep::new(policy, 100_000);
        ls.engage = true;
        let mut seen = Faults::NONE;
        ls.run_until(2_000_000, |_, e| {
            if let support::lockstep::Event::Poll(p) = e
                && let Some(t) = &p.tick
            {
                seen = seen.with(t.guard.faults);
            }
        });
        (seen, ls.rt.mode())
    }
    // With a working CCM the same drive engages: the fault is the CCM's.
    let (faults, mode) = drive(ScriptedPolicy::new(script));
    assert!(!faults.contains(Faults::CCM_ERROR));
    assert_eq!(mode, Mode::Engaged);
    let (faults, mode) = drive(BrokenCcm(ScriptedPolicy::new(script)));
    assert!(
        faults.contains(Faults::CCM_ERROR),
        "faults seen: {faults:?}"
    );
    assert_ne!(mode, Mode::Engaged);
}

#[test]
fn nan_attention_with_finite_controls_is_a_non_finite_output_fault() {
    use statedrive::control::guard::Faults;
    use statedrive::model::policy::{PolicyInput, PolicyOutput, ScriptedPolicy};
    // What NaN weights give under tract: controls through Tanh/Sigmoid come
    // out finite, the attention maps NaN.
    let policy = ScriptedPolicy::new(|_: &PolicyInput<'_>| {
        let mut o = PolicyOutput {
            steer: -1.0,
            ..PolicyOutput::default()
        };
        o.attention2[5] = f32::NAN;
        o
    });
    let mut ls = support::lockstep::Lockstep::new(policy, 100_000);
    let t = ls.tick(true);
    assert!(
        t.guard.faults.contains(Faults::NON_FINITE_OUTPUT),
        "{:?}",
        t.guard.faults
    );
}

#[test]
fn a_manifest_whose_stages_do_not_match_the_graphs_is_refused_at_check() {
    // A two-stage bundle told it is single-stage: its stage 1 attends, which
    // a single stage's token embedding never does. Before, check-bundle and
    // the benchmark took it; only verify refused, blaming the outputs.
    let dir = copy_bundle("stages-flipped");
    edit_manifest(&dir, |m| m["model"]["stages"] = 1.into());
    refused(
        &dir,
        Duration::from_secs(60),
        &[
            "stage1.onnx",
            "4 attention layers (Softmax nodes)",
            "model.stages 1 and model.depth 4 say 0",
        ],
    );
}
