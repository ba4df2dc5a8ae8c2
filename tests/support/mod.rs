//! Helpers shared by the integration tests: the exporter as a subprocess
//! (found through `$STATEDRIVE_EXPORT`, which `scripts/test.sh` sets), a
//! bundle and an episode made once per test binary, PNG fixtures, the
//! counting allocator ([`counting`]) and the runtime on a manual clock
//! with the vehicle-side sender ([`lockstep`]).
#![allow(dead_code)]

pub mod counting;
pub mod lockstep;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

/// A command for the `statedrive` binary under test. Where the tests run
/// under emulation (scripts/cross.sh sets `STATEDRIVE_TEST_RUNNER`, e.g.
/// `qemu-aarch64-static -cpu cortex-a72`), the binary is for the target too
/// and is started through the same runner: this machine has no binfmt_misc,
/// so the kernel cannot start a foreign binary by itself.
pub fn statedrive() -> Command {
    let bin = env!("CARGO_BIN_EXE_statedrive");
    match std::env::var("STATEDRIVE_TEST_RUNNER") {
        Ok(runner) if !runner.trim().is_empty() => {
            let mut words = runner.split_whitespace();
            let mut cmd = Command::new(words.next().unwrap_or_default());
            cmd.args(words).arg(bin);
            cmd
        }
        _ => Command::new(bin),
    }
}

/// Whether the tests run under emulation (qemu-user, through the runner
/// that scripts/cross.sh sets, which also sets `STATEDRIVE_TEST_RUNNER`).
pub fn emulated() -> bool {
    std::env::var("STATEDRIVE_TEST_RUNNER").is_ok_and(|r| !r.trim().is_empty())
}

/// A loop count: `native` on the machine itself, `emulated` under qemu-user,
/// where one policy step takes about 600 ms instead of 5 (measured with
/// `statedrive bench` under `qemu-aarch64-static -cpu cortex-a72`). The
/// checks are the same; only the number of frames differs.
pub fn iterations(native: usize, emulated: usize) -> usize {
    if self::emulated() { emulated } else { native }
}

/// The `statedrive-export` executable; fails the test with a clear message if unset.
pub fn exporter() -> PathBuf {
    match std::env::var_os("STATEDRIVE_EXPORT") {
        Some(p) => PathBuf::from(p),
        None => panic!(
            "STATEDRIVE_EXPORT is not set: these tests call the Python exporter; \
             run scripts/test.sh, or set it to the statedrive-export of the venv \
             that scripts/setup-python.sh prints"
        ),
    }
}

/// Run the exporter; panics with its stderr on failure.
pub fn export(args: &[&str]) -> String {
    let out = Command::new(exporter())
        .args(args)
        .output()
        .expect("cannot start statedrive-export");
    assert!(
        out.status.success(),
        "statedrive-export {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("exporter output is not UTF-8")
}

/// A scratch folder kept for the life of the test binary.
pub fn scratch() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| tempfile::tempdir().expect("no temp dir"))
        .path()
}

/// A seed-11 bundle made once per test binary.
pub fn bundle() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch().join("bundle");
        export(&["init", "--seed", "11", "--out", dir.to_str().unwrap()]);
        dir
    })
}

/// A generated 800x600 episode of 40 frames made once per test binary.
pub fn episode() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = scratch().join("episode");
        export(&[
            "synth",
            "--out",
            dir.to_str().unwrap(),
            "--frames",
            "40",
            "--seed",
            "4",
        ]);
        dir
    })
}

/// An RGB24 image in memory: the runtime's own type and PNG reader.
pub use statedrive::io::camera::RgbImage as Rgb;

/// Deterministic noise (a xorshift), so every pixel value and edge case occurs.
pub fn noise(width: usize, height: usize, seed: u64) -> Rgb {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let rgb = (0..width * height * 3)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect();
    Rgb { width, height, rgb }
}

/// Write an image as a PNG.
pub fn save_png(img: &Rgb, path: &Path) {
    image::save_buffer(
        path,
        &img.rgb,
        img.width as u32,
        img.height as u32,
        image::ColorType::Rgb8,
    )
    .expect("cannot write PNG");
}

/// Largest absolute difference between two equally long slices.
pub fn max_abs_diff(a: &[f32], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(x, y)| (f64::from(*x) - y).abs())
        .fold(0.0, f64::max)
}

/// Copy a folder tree.
pub fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for entry in std::fs::read_dir(src).unwrap() {
        let entry = entry.unwrap();
        let to = dst.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &to);
        } else {
            std::fs::copy(entry.path(), to).unwrap();
        }
    }
}
