//! The shipped model (`runtime/reference`, docs/driving.md): the committed
//! bundle passes `check-bundle`, its provenance names its training by
//! relative names and hashes (no machine's path), and in lockstep through
//! the runtime (camera, CAN both ways, guard) it drives to the goal on two
//! fixed empty routes of the training town, suite seed 1. A bundle that no
//! longer drives fails here, not in a benchmark someone has to remember to
//! run.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use std::path::{Path, PathBuf};

use support::statedrive;

fn reference() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("reference")
}

fn manifest() -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(reference().join("manifest.json")).unwrap()).unwrap()
}

/// Every string anywhere under `v`, with its JSON path.
fn strings<'a>(v: &'a serde_json::Value, at: String, out: &mut Vec<(String, &'a str)>) {
    match v {
        serde_json::Value::String(s) => out.push((at, s)),
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                strings(x, format!("{at}[{i}]"), out);
            }
        }
        serde_json::Value::Object(o) => {
            for (k, x) in o {
                strings(x, format!("{at}.{k}"), out);
            }
        }
        _ => {}
    }
}

#[test]
fn the_committed_bundle_checks_and_says_where_it_came_from() {
    let (ok, text) = support::check_bundle(&reference());
    assert!(ok, "check-bundle runtime/reference: {text}");
    let m = manifest();
    let p = &m["provenance"];
    assert_eq!(p["source"], "checkpoint", "{p}");
    let sha = p["checkpoint_sha256"].as_str().unwrap();
    assert!(
        sha.len() == 64 && sha.chars().all(|c| c.is_ascii_hexdigit()),
        "{sha}"
    );
    let t = &p["training"];
    assert!(t["epoch"].as_u64().unwrap() >= 1, "{t}");
    let commit = t["code"]["commit"].as_str().unwrap();
    assert_eq!(commit.len(), 40, "{commit}");
    assert_eq!(t["code"]["dirty"], false, "trained from uncommitted code");
    assert!(
        t["data"]["frames"].as_u64().unwrap() > 100_000,
        "{}",
        t["data"]
    );
    assert!(
        t["metrics"]["val_mae"].as_f64().is_some(),
        "{}",
        t["metrics"]
    );
    assert!(
        t["metrics"]["drive_success"].as_f64().is_some(),
        "{}",
        t["metrics"]
    );
    let mut all = Vec::new();
    strings(p, "provenance".into(), &mut all);
    for (at, s) in all {
        assert!(
            !s.starts_with('/') && !s.contains(":\\") && !s.starts_with('~'),
            "{at} holds a machine's path: {s}"
        );
    }
}

#[test]
fn the_reference_model_drives_to_the_goal_on_two_empty_routes() {
    // The bundle is loaded and driven like any other; the routes are
    // training-empty r00 (Town01, weather 1) and r02 (weather 6) of suite
    // seed 1, which the model drove at every epoch of its run's evaluation
    // (docs/driving.md): a regression here means the shipped model, the
    // runtime or the world changed what the car does.
    if support::emulated() {
        // Under qemu-user one policy step takes ~600 ms: ~1,000 ticks.
        eprintln!("skipped under emulation: the drive is checked natively");
        return;
    }
    let out = support::scratch().join("reference");
    let bundle = reference();
    let o = statedrive()
        .args(["world", "benchmark", "--bundle"])
        .arg(&bundle)
        .args([
            "--name",
            "reference",
            "--seed",
            "1",
            "--only",
            "training-empty-r00",
            "--only",
            "training-empty-r02",
            "--jobs",
            "2",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let mut driven = 0;
    for ep in ["training-empty-r00-w1", "training-empty-r02-w6"] {
        let path = out.join("reference").join(ep).join("score.json");
        let v: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        let s = &v["score"];
        assert_eq!(s["outcome"], "success", "{ep}: {s}");
        assert_eq!(s["completion"].as_f64().unwrap(), 1.0, "{ep}: {s}");
        assert_eq!(s["disengagements"].as_u64().unwrap(), 0, "{ep}: {s}");
        driven += 1;
    }
    assert_eq!(driven, 2);
}
