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

/// A copy of the seed-11 bundle in the scratch folder, to damage.
pub fn copy_bundle(name: &str) -> PathBuf {
    let dst = scratch().join(name);
    copy_dir(bundle(), &dst);
    dst
}

/// Edit a bundle's manifest as JSON.
pub fn edit_manifest(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    f(&mut m);
    std::fs::write(path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
}

/// Make the manifest's size and sha256 of `rel` those of the file now there.
pub fn rehash(dir: &Path, rel: &str) {
    use sha2::Digest;
    let bytes = std::fs::read(dir.join(rel)).unwrap();
    let digest = hex::encode(sha2::Sha256::digest(&bytes));
    edit_manifest(dir, |m| {
        m["files"][rel]["sha256"] = digest.into();
        m["files"][rel]["bytes"] = bytes.len().into();
    });
}

/// `statedrive check-bundle DIR`: whether it passed, and its stderr.
pub fn check_bundle(dir: &Path) -> (bool, String) {
    let out = statedrive().arg("check-bundle").arg(dir).output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Run `cmd` for at most `limit`; its exit status (`None`: still running
/// at the limit, then killed), stdout and stderr.
pub fn run_with_limit(
    cmd: &mut Command,
    limit: std::time::Duration,
) -> (Option<std::process::ExitStatus>, String, String) {
    use std::io::Read;
    use std::process::Stdio;
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut out = String::new();
    let mut err = String::new();
    child
        .stdout
        .take()
        .unwrap()
        .read_to_string(&mut out)
        .unwrap();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    (status, out, err)
}

/// Make a FIFO at `path`.
pub fn mkfifo(path: &Path) {
    let status = Command::new("mkfifo").arg(path).status().unwrap();
    assert!(status.success(), "mkfifo {}", path.display());
}

/// Every frame of `message` (default DBC) in a candump log, as the values
/// of `signals`; every line must parse.
pub fn logged(log: &str, message: &str, signals: &[&str]) -> Vec<Vec<f64>> {
    let db = statedrive_can::database::Database::parse(statedrive_can::STATEDRIVE_DBC).unwrap();
    let (_, m) = db.by_name(message).unwrap();
    log.lines()
        .map(|l| statedrive_can::candump::parse_line(l).unwrap())
        .filter(|f| f.id == m.id)
        .map(|f| {
            signals
                .iter()
                .map(|n| {
                    m.decode_signal(m.signal_index(n).unwrap(), f.payload())
                        .unwrap()
                        .unwrap()
                })
                .collect()
        })
        .collect()
}
