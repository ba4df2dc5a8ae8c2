//! `statedrive camera probe`: open a `--camera` source as `statedrive run`
//! does, take frames for a while and report what came, as JSON on stdout.
//!
//! Owns the probe's arguments and its report: frames, drops, the interval
//! between frames and, where the source stamps them, their age on arrival,
//! and the mean colour of eight vertical bands of the last frame's lowest
//! quarter (a test pattern's colour bars, below the text a test driver
//! draws at the top: the HIL test compares a camera's formats by them). For commissioning a camera and for the HIL tests; it
//! allocates as it likes and is never part of the loop.

use std::time::{Duration, Instant};

use anyhow::{Result, bail};
use clap::{Args, Subcommand};
use serde_json::json;

use statedrive::io::camera::{self, CameraError};

#[derive(Subcommand)]
pub enum CameraCmd {
    /// Take frames from a source and report them (JSON on stdout).
    Probe(ProbeArgs),
}

#[derive(Args)]
pub struct ProbeArgs {
    /// The source, as `statedrive run --camera` takes it.
    #[arg(long)]
    camera: String,
    /// Frames to take (1 to 100000).
    #[arg(long, default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    frames: u64,
    /// Give up after this many seconds without a frame.
    #[arg(long, default_value_t = 5.0)]
    timeout: f64,
}

pub fn run(cmd: CameraCmd) -> Result<()> {
    match cmd {
        CameraCmd::Probe(args) => probe(&args),
    }
}

/// Median and maximum, ms.
fn summary(v: &mut [f64]) -> serde_json::Value {
    if v.is_empty() {
        return serde_json::Value::Null;
    }
    v.sort_by(f64::total_cmp);
    json!({"median": v[v.len() / 2], "max": v[v.len() - 1], "n": v.len()})
}

fn probe(args: &ProbeArgs) -> Result<()> {
    if !(0.1..=600.0).contains(&args.timeout) {
        bail!("--timeout {}: between 0.1 and 600 seconds", args.timeout);
    }
    let mut cam = camera::open(&args.camera)?;
    let (w, h) = cam.size();
    let opened = Instant::now();
    let (mut got, mut last_at, mut last_seq, mut first_seq) = (0u64, None::<Instant>, 0u64, None);
    let (mut intervals, mut ages) = (Vec::new(), Vec::new());
    let mut bands = Vec::new();
    let mut waited = Instant::now();
    let mut first_ms = None;
    while got < args.frames {
        match cam.next_frame(Duration::from_millis(100)) {
            Ok(Some(f)) => {
                let now = Instant::now();
                if let Some(t) = last_at {
                    intervals.push(now.duration_since(t).as_secs_f64() * 1e3);
                }
                if let Some(c) = f.captured {
                    ages.push(now.saturating_duration_since(c).as_secs_f64() * 1e3);
                }
                first_ms.get_or_insert(now.duration_since(opened).as_secs_f64() * 1e3);
                first_seq.get_or_insert(f.seq);
                last_seq = f.seq;
                last_at = Some(now);
                waited = now;
                got += 1;
                if got == args.frames {
                    bands = colour_bands(f.rgb, w, h);
                }
            }
            Ok(None) if waited.elapsed().as_secs_f64() > args.timeout => {
                bail!(
                    "camera {}: no frame for {} s after {got} frame(s)",
                    args.camera,
                    args.timeout
                )
            }
            Ok(None) => {}
            Err(CameraError::Closed(_)) => break,
            Err(e) => return Err(e.into()),
        }
    }
    let report = json!({
        "camera": args.camera,
        "width": w,
        "height": h,
        "frames": got,
        "dropped": cam.dropped(),
        "first_seq": first_seq,
        "last_seq": last_seq,
        "first_frame_ms": first_ms,
        "interval_ms": summary(&mut intervals),
        "age_ms": summary(&mut ages),
        "bands": bands,
    });
    println!("{report}");
    Ok(())
}

/// The mean R, G, B of eight equal vertical bands of the frame's lowest
/// quarter, each band's middle three quarters (away from the bars' edges
/// and from the text a test driver draws from the top: vivid's covers
/// about 160 rows).
fn colour_bands(rgb: &[u8], w: usize, h: usize) -> Vec<[u32; 3]> {
    let mut out = Vec::new();
    for band in 0..8 {
        let (x0, x1) = (band * w / 8 + w / 32, (band + 1) * w / 8 - w / 32);
        let mut sum = [0u64; 3];
        let mut n = 0u64;
        for y in 3 * h / 4..h {
            for x in x0..x1.max(x0 + 1).min(w) {
                let p = &rgb[(y * w + x) * 3..][..3];
                for c in 0..3 {
                    sum[c] += u64::from(p[c]);
                }
                n += 1;
            }
        }
        out.push(sum.map(|s| (s / n.max(1)) as u32));
    }
    out
}
