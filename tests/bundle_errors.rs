//! Bad bundles are refused at start with an error naming the file and field,
//! by the library and by `statedrive check-bundle` (non-zero exit).
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

mod support;

use statedrive::model::bundle::{Bundle, BundleError};
use statedrive::model::manifest::ManifestError;
use support::{bundle, scratch};

use support::{check_bundle, copy_bundle as copy, edit_manifest, rehash};

#[test]
fn a_good_bundle_checks_and_plans() {
    let b = Bundle::open(bundle()).unwrap();
    assert_eq!(b.parts().count(), 10);
    let plans = b.plan().unwrap();
    assert_eq!(plans.branches.len(), 4);
    let total: u64 = b.parts().map(|p| p.parameters).sum();
    assert_eq!(total, 2_321_133);
    let (ok, err) = check_bundle(bundle());
    assert!(ok, "{err}");
}

#[test]
fn a_tampered_file_is_refused_naming_it() {
    let dir = copy("tampered");
    let path = dir.join("left/stage2.onnx");
    let mut bytes = std::fs::read(&path).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0xff;
    std::fs::write(&path, bytes).unwrap();
    match Bundle::open(&dir) {
        Err(BundleError::Hash { path, .. }) => assert!(path.ends_with("left/stage2.onnx")),
        other => panic!("expected a hash error, got {other:?}"),
    }
    let (ok, err) = check_bundle(&dir);
    assert!(!ok);
    assert!(
        err.contains("left/stage2.onnx") && err.contains("sha256"),
        "{err}"
    );
}

#[test]
fn a_missing_file_is_refused_naming_it() {
    let dir = copy("missing");
    std::fs::remove_file(dir.join("ccm.onnx")).unwrap();
    let err = Bundle::open(&dir).unwrap_err();
    assert!(matches!(err, BundleError::Io { .. }), "{err:?}");
    assert!(err.to_string().contains("ccm.onnx"), "{err}");
}

#[test]
fn an_unknown_format_version_is_refused() {
    let dir = copy("version");
    edit_manifest(&dir, |m| m["format_version"] = 2.into());
    match Bundle::open(&dir) {
        Err(BundleError::Manifest {
            source: ManifestError::Unsupported { field, .. },
            ..
        }) => assert_eq!(field, "format_version"),
        other => panic!("expected a version error, got {other:?}"),
    }
    let (ok, err) = check_bundle(&dir);
    assert!(
        !ok && err.contains("manifest.json") && err.contains("format_version"),
        "{err}"
    );
}

#[test]
fn a_manifest_shape_that_breaks_the_contract_is_refused() {
    let dir = copy("shape");
    edit_manifest(&dir, |m| {
        m["files"]["right/stage1.onnx"]["outputs"][1]["shape"] = serde_json::json!([1, 4]);
    });
    let err = Bundle::open(&dir).unwrap_err().to_string();
    assert!(
        err.contains(r#"files["right/stage1.onnx"].outputs"#),
        "{err}"
    );
}

#[test]
fn a_graph_whose_io_differs_from_the_manifest_is_refused() {
    // stage 2 in the place of stage 1, with its hash updated: only the
    // graph check can catch it.
    let dir = copy("graph_io");
    std::fs::copy(dir.join("left/stage2.onnx"), dir.join("left/stage1.onnx")).unwrap();
    rehash(&dir, "left/stage1.onnx");
    match Bundle::open(&dir) {
        Err(BundleError::GraphIo { path, kind, .. }) => {
            assert!(path.ends_with("left/stage1.onnx"));
            assert_eq!(kind, "inputs");
        }
        other => panic!("expected a graph I/O error, got {other:?}"),
    }
}

#[test]
fn a_file_that_is_not_onnx_is_refused() {
    let dir = copy("not_onnx");
    std::fs::write(
        dir.join("backbone.onnx"),
        b"definitely not protobuf \xff\xff\xff",
    )
    .unwrap();
    rehash(&dir, "backbone.onnx");
    let err = Bundle::open(&dir).unwrap_err();
    assert!(matches!(err, BundleError::Onnx { .. }), "{err:?}");
    assert!(err.to_string().contains("backbone.onnx"), "{err}");
}

#[test]
fn a_manifest_that_is_not_json_is_refused() {
    let dir = copy("not_json");
    std::fs::write(dir.join("manifest.json"), "{ \"format\": ").unwrap();
    let err = Bundle::open(&dir).unwrap_err().to_string();
    assert!(
        err.contains("manifest.json") && err.contains("not a valid manifest"),
        "{err}"
    );
}

#[test]
fn no_bundle_at_all_is_a_clear_error() {
    let (ok, err) = check_bundle(&scratch().join("nothing-here"));
    assert!(
        !ok && err.contains("manifest.json") && err.contains("cannot read"),
        "{err}"
    );
}

#[test]
fn a_truncated_file_is_refused() {
    // Truncated with the manifest left alone: the size check names it.
    let dir = copy("truncated");
    let path = dir.join("straight/stage1.onnx");
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 3]).unwrap();
    let err = Bundle::open(&dir).unwrap_err();
    assert!(matches!(err, BundleError::Size { .. }), "{err:?}");
    assert!(err.to_string().contains("straight/stage1.onnx"), "{err}");
    // Truncated and re-hashed (a broken exporter): the ONNX parser refuses it.
    rehash(&dir, "straight/stage1.onnx");
    let err = Bundle::open(&dir).unwrap_err();
    assert!(matches!(err, BundleError::Onnx { .. }), "{err:?}");
}

/// A valid vehicle state for `infer`.
const STATE: [&str; 8] = [
    "--speed",
    "2",
    "--steer",
    "0",
    "--throttle",
    "0.1",
    "--brake",
    "0",
];

fn infer(args: &[&str]) -> (bool, String) {
    let out = support::statedrive()
        .args(["infer", "--bundle", bundle().to_str().unwrap()])
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn infer_refuses_bad_commands_images_and_states() {
    let good = support::episode().join("CentralRGB_00003.png");
    let good = good.to_str().unwrap();
    let state = STATE;
    let with = |image: &str, command: &str| {
        let mut v = vec!["--image", image, "--command", command];
        v.extend_from_slice(&state);
        infer(&v)
    };
    let (ok, err) = with(good, "u_turn");
    assert!(!ok && err.contains("unknown command \"u_turn\""), "{err}");

    let text = scratch().join("not-an-image.png");
    std::fs::write(&text, "hello").unwrap();
    let (ok, err) = with(text.to_str().unwrap(), "left");
    assert!(
        !ok && err.contains("not-an-image.png") && err.contains("not a readable image"),
        "{err}"
    );

    let (ok, err) = with(scratch().join("absent.png").to_str().unwrap(), "left");
    assert!(!ok && err.contains("absent.png"), "{err}");

    // A grey-scale PNG is converted to RGB, as the exporter's reader does.
    let grey = scratch().join("grey.png");
    image::save_buffer(
        &grey,
        &vec![90u8; 320 * 240],
        320,
        240,
        image::ColorType::L8,
    )
    .unwrap();
    let (ok, err) = with(grey.to_str().unwrap(), "left");
    assert!(ok, "{err}");

    for (flag, value) in [("--speed", "NaN"), ("--steer", "inf"), ("--brake", "1.5")] {
        let mut v = vec!["--image", good, "--command", "left"];
        let mut s = state.to_vec();
        let i = s.iter().position(|a| *a == flag).unwrap();
        s[i + 1] = value;
        v.extend_from_slice(&s);
        let (ok, err) = infer(&v);
        assert!(!ok && err.contains(flag), "{flag}={value}: {err}");
    }
}

#[test]
fn infer_explain_draws_both_stages_on_the_frame_and_refuses_a_name_that_is_not_png() {
    let good = support::episode().join("CentralRGB_00003.png");
    let frame = image::open(&good).unwrap().to_rgb8();
    let state = STATE;
    let out = scratch().join("explain.png");
    let _ = std::fs::remove_file(&out);
    let mut v = vec![
        "--image",
        good.to_str().unwrap(),
        "--command",
        "left",
        "--explain",
        out.to_str().unwrap(),
    ];
    v.extend_from_slice(&state);
    let (ok, err) = infer(&v);
    assert!(ok, "{err}");
    let pic = image::open(&out).unwrap().to_rgb8();
    // Stage 1 beside stage 2, each at the camera's size.
    assert_eq!(pic.dimensions(), (2 * frame.width(), frame.height()));
    // Below the crop box (the car's bonnet) the frame is untouched in both.
    let y = frame.height() - 2;
    for x in [5, frame.width() / 2] {
        assert_eq!(pic.get_pixel(x, y), frame.get_pixel(x, y));
        assert_eq!(pic.get_pixel(frame.width() + x, y), frame.get_pixel(x, y));
    }
    // A name that is not .png is refused before any work.
    let bad = scratch().join("explain.jpg");
    let i = v.iter().position(|a| *a == "--explain").unwrap();
    let bad_s = bad.to_str().unwrap().to_string();
    v[i + 1] = &bad_s;
    let (ok, err) = infer(&v);
    assert!(
        !ok && err.contains("--explain") && err.contains("NAME.png"),
        "{err}"
    );
    assert!(!bad.exists());
}
