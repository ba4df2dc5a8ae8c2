//! Bad camera sources and images: rates and sizes out of range (once a
//! panic converting the frame period), 16-bit PNGs (once read differently
//! from the training side), PNGs too large to decode, and `bench` counts
//! that would not fit in memory.

use std::path::Path;
use std::time::Duration;

use statedrive::io::camera::{CameraError, CameraSpec};

use crate::support::{self, bundle, scratch};

/// Run the binary (at most a minute): exit code and stderr.
fn run(args: &[&str]) -> (Option<i32>, String) {
    let (status, _, err) =
        support::run_with_limit(support::statedrive().args(args), Duration::from_secs(60));
    (status.and_then(|s| s.code()), err)
}

/// Refused with exit 1 and one `error:` line holding every `wants`.
fn refused(args: &[&str], wants: &[&str]) {
    crate::refused_within(
        support::statedrive().args(args),
        Duration::from_secs(60),
        wants,
    );
}

#[test]
fn rates_and_sizes_out_of_range_are_refused_where_parsed() {
    for (spec, want) in [
        (
            "raw:-:8x6@1e-300",
            "frame rate 1e-300 is outside [0.1, 1000]",
        ),
        ("raw:-:8x6@inf", "frame rate inf is outside"),
        ("raw:-:8x6@NaN", "frame rate NaN is outside"),
        ("raw:-:8x6@-5", "frame rate -5.0 is outside"),
        ("raw:-:8x6@ten", "frame rate \"ten\" is not a number"),
        ("png:/tmp@1e-300", "frame rate 1e-300 is outside"),
        ("raw:-:0x0@10", "each side must be 1 to 8192 pixels"),
        ("raw:-:100000x1@10", "each side must be 1 to 8192 pixels"),
        (
            "raw:-:8192x8192@10",
            "8192x8192: 201326592 bytes of RGB, more than the 67108864 (64 MiB) a camera frame may have",
        ),
        ("raw::8x6@10", "no path"),
        ("v4l:/dev/video0", "expected raw:PATH:WxH@FPS"),
        ("v4l:/dev/video0:320x240@0", "frame rate 0.0 is outside"),
        (
            "v4l:/dev/video0:9000x240@10",
            "each side must be 1 to 8192 pixels",
        ),
        ("v4l::320x240@10", "no device"),
        (
            "v4l:/dev/video0:320x240@10:nv12",
            "\"nv12\" is not one of rgb24",
        ),
    ] {
        match CameraSpec::parse(spec) {
            Err(e @ CameraError::Spec { .. }) => {
                assert!(e.to_string().contains(want), "{spec}: {e}");
            }
            other => panic!("{spec}: {other:?}"),
        }
    }
    // And through the command line: an error line, not a panic (exit 101).
    refused(
        &[
            "run",
            "--policy",
            "scripted:0.3",
            "--camera",
            "raw:/dev/null:8x6@1e-300",
        ],
        &["--camera", "frame rate 1e-300 is outside [0.1, 1000]"],
    );
}

#[test]
fn a_v4l_source_that_is_not_a_capture_device_is_refused_at_start() {
    // A regular file and a character device that is not V4L2: refused by
    // name at start, never a panic or a loop without frames.
    let file = scratch().join("not-a-camera");
    std::fs::write(&file, b"frames?").unwrap();
    let spec = format!("v4l:{}:320x240@10", file.display());
    refused(
        &["run", "--policy", "scripted:0.3", "--camera", &spec],
        &["not-a-camera", "not a V4L2 device (VIDIOC_QUERYCAP"],
    );
    refused(
        &[
            "run",
            "--policy",
            "scripted:0.3",
            "--camera",
            "v4l:/dev/null:320x240@10:yuyv",
        ],
        &["/dev/null", "not a V4L2 device"],
    );
    refused(
        &["camera", "probe", "--camera", "v4l:/dev/video77:320x240@10"],
        &["/dev/video77", "No such file"],
    );
}

#[test]
fn an_episode_whose_rate_is_out_of_range_is_refused() {
    let dir = scratch().join("episode-fps");
    support::copy_dir(support::episode(), &dir);
    for fps in ["1e-320", "1e-9", "0", "1e6"] {
        std::fs::write(dir.join("metadata.json"), format!("{{\"fps\": {fps}}}")).unwrap();
        refused(
            &[
                "run",
                "--policy",
                "scripted:0.3",
                "--camera",
                &format!("episode:{}", dir.display()),
            ],
            &["metadata.json", "field 'fps'", "outside [0.1, 1000]"],
        );
    }
}

/// A PNG with this header and a tiny (valid) image stream: dimensions and
/// bit depth are what a decoder reads first.
fn png_header_only(path: &Path, width: u32, height: u32) {
    fn crc32(bytes: &[u8]) -> u32 {
        let mut c = 0xFFFF_FFFFu32;
        for &b in bytes {
            c ^= u32::from(b);
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0xEDB8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
        }
        !c
    }
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend_from_slice(&(data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend_from_slice(data);
        out.extend_from_slice(&body);
        out.extend_from_slice(&crc32(&body).to_be_bytes());
    }
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend_from_slice(&width.to_be_bytes());
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8-bit RGB
    chunk(&mut png, b"IHDR", &ihdr);
    chunk(
        &mut png,
        b"IDAT",
        &[0x78, 0x9c, 0x03, 0x00, 0x00, 0x00, 0x00, 0x01],
    );
    chunk(&mut png, b"IEND", &[]);
    std::fs::write(path, png).unwrap();
}

fn infer(image: &Path) -> Vec<String> {
    vec![
        "infer".into(),
        "--bundle".into(),
        bundle().display().to_string(),
        "--image".into(),
        image.display().to_string(),
        "--command".into(),
        "follow_lane".into(),
        "--speed".into(),
        "3".into(),
        "--steer".into(),
        "0".into(),
        "--throttle".into(),
        "0".into(),
        "--brake".into(),
        "0".into(),
    ]
}

#[test]
fn a_16_bit_png_is_refused_like_the_training_side_refuses_it() {
    let path = scratch().join("sixteen.png");
    let px: Vec<u8> = (0..40 * 30 * 3 * 2).map(|i| (i * 7) as u8).collect();
    image::save_buffer(&path, &px, 40, 30, image::ColorType::Rgb16).unwrap();
    let args = infer(&path);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    refused(&args, &["sixteen.png", "16 bits per channel", "only 8-bit"]);
    let gray = scratch().join("gray16.png");
    let px: Vec<u8> = (0..40 * 30 * 2).map(|i| (i * 3) as u8).collect();
    image::save_buffer(&gray, &px, 40, 30, image::ColorType::L16).unwrap();
    let args = infer(&gray);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    refused(&args, &["gray16.png", "16 bits per channel"]);
    // 8-bit gray, gray + alpha and RGBA are read (converted to RGB).
    for (name, color, channels) in [
        ("gray8.png", image::ColorType::L8, 1),
        ("graya8.png", image::ColorType::La8, 2),
        ("rgba8.png", image::ColorType::Rgba8, 4),
    ] {
        let p = scratch().join(name);
        let px = vec![77u8; 40 * 30 * channels];
        image::save_buffer(&p, &px, 40, 30, color).unwrap();
        let img = statedrive::io::camera::RgbImage::load(&p).unwrap();
        assert_eq!((img.width, img.height), (40, 30));
        assert!(img.rgb.iter().all(|&v| v == 77), "{name}");
    }
}

#[test]
fn a_png_too_large_to_decode_is_refused_from_its_header() {
    let path = scratch().join("huge.png");
    png_header_only(&path, 60_000, 60_000);
    let args = infer(&path);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    refused(&args, &["huge.png", "not a readable image"]);
    let e = statedrive::io::camera::RgbImage::load(&path).unwrap_err();
    assert!(e.to_string().to_lowercase().contains("limit"), "{e}");
    // A FIFO where an image should be: refused at once, not a hang.
    let fifo = scratch().join("image.fifo");
    support::mkfifo(&fifo);
    let args = infer(&fifo);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    refused(&args, &["image.fifo", "not a regular file (a FIFO)"]);
}

#[test]
fn simulator_numbers_are_bounded_where_parsed() {
    // A speed beyond f32 once went on CAN as 0 m/s.
    for (args, want) in [
        (&["--speed", "1e39"][..], "--speed"),
        (&["--speed", "NaN"][..], "--speed"),
        (&["--duration=-1"][..], "--duration"),
        (&["--fps", "1e-300"][..], "--fps"),
        (
            &["--heartbeat-timeout-ms", "0"][..],
            "--heartbeat-timeout-ms",
        ),
    ] {
        let mut all = vec!["sim", "--can", "vcan-none"];
        all.extend_from_slice(args);
        let (code, err) = run(&all);
        assert_eq!(code, Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
    for (args, want) in [
        (&["--nav", "1e300:3"][..], "outside [0, 86400]"),
        (&["--flood", "100000:1-2"][..], "count of 1 to 100"),
        (
            &["--camera-size", "100000x100000"][..],
            "each side must be 1 to 8192",
        ),
        (
            // Each side in range, the frame not: said before anything starts.
            &["--camera-size", "8192x8192"][..],
            "201326592 bytes of RGB, more than the 67108864 (64 MiB)",
        ),
    ] {
        let mut all = vec!["sim", "--can", "vcan-none"];
        all.extend_from_slice(args);
        refused(&all, &[want]);
    }
}

#[test]
fn bench_counts_are_bounded_where_parsed() {
    let b = bundle().display().to_string();
    for (flag, value) in [
        ("--frames", "1000000000000000000"),
        ("--frames", "0"),
        ("--warmup", "1000000000000"),
    ] {
        let (code, err) = run(&["bench", "--bundle", &b, flag, value]);
        assert_eq!(code, Some(2), "{flag} {value}: {err}");
        assert!(err.contains(flag) && err.contains("is not in"), "{err}");
    }
}
