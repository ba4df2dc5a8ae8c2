//! `statedrive replay`: drive a recorded CARLA100 episode through the
//! [`Runtime`], the same RX checks, control core, guard, TX schedule and TX
//! path as the vehicle, with the file CAN backend (a candump log).
//!
//! The recorded speed, driver overrides (none) and navigation command go out
//! from the vehicle-side sender ([`VehicleSender`]: each message at its DBC
//! cycle time, with counters and checksums) and are received by the
//! runtime; each camera frame arrives at its time on the episode's clock
//! (a manual clock, `1/fps` apart); the drive command and the status
//! heartbeat go out on the runtime's own schedule (`DRIVE_COMMAND` every 50
//! ms, `RUNTIME_STATUS` every 100 ms with the default DBC, whatever the
//! camera rate). Every frame, both directions, is written in time order
//! into `OUT/can.log` (candump format, as a bus capture), which therefore
//! depends only on the bundle and the episode: byte-identical run to run.
//! The replay covers `[0, frames / fps)` and engages once, at the first tick
//! the guard allows. Measured latencies (monotonic clock) go to
//! `OUT/telemetry.jsonl` and the summary, never into the CAN log;
//! `TICK_LATENCY` in the log is the latency on the episode's clock (0).
//! `OUT` is written all or nothing ([`OutputDir`]): a replay that fails
//! leaves an earlier `OUT` as it was.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context, Result};
use serde_json::json;

use statedrive::Runtime;
use statedrive::control::clock::{ManualClock, MonotonicClock, now_us};
use statedrive::control::guard::{Faults, GuardTally, Interventions};
use statedrive::files::OutputDir;
use statedrive::io::camera::RgbImage;
use statedrive::io::episode::Episode;
use statedrive::model::tract_policy::TractPolicy;
use statedrive_can::candump;
use statedrive_can::frame::CanFrame;
use statedrive_can::vehicle::{Tamper, VehicleSender, VehicleSignals};

use crate::vehicle::VehicleArgs;

/// `statedrive replay` arguments.
#[derive(clap::Args)]
pub struct ReplayArgs {
    /// The bundle folder.
    #[arg(long)]
    pub bundle: PathBuf,
    /// The episode folder (CARLA100 format).
    #[arg(long)]
    pub episode: PathBuf,
    /// Output folder: can.log, telemetry.jsonl, summary.txt.
    #[arg(long)]
    pub out: PathBuf,
    /// The vehicle: config, DBC and mapping.
    #[command(flatten)]
    pub vehicle: VehicleArgs,
}

/// The files replay writes into `--out`: the only ones an earlier `--out`
/// may hold for replay to replace it.
const OUTPUTS: [&str; 3] = ["can.log", "telemetry.jsonl", "summary.txt"];

/// µs added to the episode's clock in the CAN log (a fixed epoch, so the log
/// is reproducible).
const LOG_EPOCH_US: u64 = 1_700_000_000_000_000;

fn log_frame(out: &mut String, at_us: u64, f: &CanFrame) {
    let _ = candump::write_frame(out, f, LOG_EPOCH_US + at_us, "replay0");
    out.push('\n');
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

pub fn run(a: ReplayArgs) -> Result<()> {
    let (cfg, db, map) = a.vehicle.load()?;
    let episode = Episode::open(&a.episode)?;
    let first = RgbImage::load(&episode.frames[0].image)?;
    let (w, h) = (first.width, first.height);
    let (_bundle, policy) = if episode.compact {
        // The compact form: frames already cropped and resized by the
        // bundle's preprocessing; cropping them again would feed the model
        // a strip of a strip.
        let model = (
            statedrive::model::contract::IMAGE_WIDTH,
            statedrive::model::contract::IMAGE_HEIGHT,
        );
        if (w, h) != model {
            anyhow::bail!(
                "{}: {w}x{h}, but metadata.json says compact (frames of {}x{})",
                episode.frames[0].image.display(),
                model.0,
                model.1
            );
        }
        TractPolicy::load_applied(&a.bundle)?
    } else {
        TractPolicy::load(&a.bundle, w, h)?
    };
    // All or nothing: written in a temporary sibling, put in place at the end.
    let out = OutputDir::create(&a.out, &OUTPUTS)?;
    let dir = out.path().to_path_buf();

    let mut rt = Runtime::new(policy, cfg, db.clone(), map.clone(), (w, h));
    let mut vehicle = VehicleSender::new(db, map);
    let clock = ManualClock::at(0);
    let mono = MonotonicClock::new();
    let n = episode.frames.len();
    let dt_us = (1e6 / episode.fps).round() as u64;
    let end_us = n as u64 * dt_us;

    let mut can_log = String::new();
    let mut telemetry = std::io::BufWriter::new(
        std::fs::File::create(dir.join("telemetry.jsonl"))
            .with_context(|| format!("{}: cannot create", dir.join("telemetry.jsonl").display()))?,
    );
    let mut latencies = Vec::with_capacity(n);
    let mut misses = 0u64;
    let mut tally = GuardTally::default();
    let mut transitions = Vec::new();
    let mut abs_err = [0f64; 3];
    let mut predicted = 0u64;
    let mut tx_frames = 0u64;
    let mut next_frame = 0usize;

    loop {
        let frame_due = if next_frame < n {
            next_frame as u64 * dt_us
        } else {
            u64::MAX
        };
        let t = frame_due.min(vehicle.next_due_us()).min(rt.poll_at());
        if t >= end_us {
            break;
        }
        // The frame whose time covers t: the vehicle reports its speed and
        // command.
        let i = ((t / dt_us) as usize).min(n - 1);
        let rec = &episode.frames[i];
        let signals = VehicleSignals {
            speed: f64::from(rec.speed),
            nav: rec.directions,
            ..VehicleSignals::default()
        };
        vehicle.poll(t, &signals, |_| Tamper::default(), &mut |f| {
            log_frame(&mut can_log, t, &f);
            // A rejection is counted by the runtime and shows in the summary.
            let _ = rt.receive(&f, t);
        });
        if t == frame_due {
            let img = RgbImage::load(&rec.image)?;
            if (img.width, img.height) != (w, h) {
                anyhow::bail!(
                    "{}: {}x{}, the episode's first frame is {w}x{h}",
                    rec.image.display(),
                    img.width,
                    img.height
                );
            }
            rt.camera_frame(&img.rgb, i as u64, t)?;
            next_frame += 1;
        }
        if tally.engaged == 0 {
            rt.request_engage();
        }
        clock.set(t);
        let t0 = now_us(&mono);
        let p = rt.poll(&clock);
        let latency_us = now_us(&mono) - t0;
        for f in &p.tx {
            log_frame(&mut can_log, t, f);
            tx_frames += 1;
        }
        let Some(out) = p.tick else { continue };
        latencies.push(latency_us as f64 / 1e3);
        if latency_us > u64::from(cfg.timeouts.deadline_ms) * 1000 {
            misses += 1;
        }
        let g = out.guard;
        tally.add(&g);
        if let Some(tr) = g.transition {
            transitions.push(format!(
                "tick {i}: {} -> {} ({})",
                tr.from.name(),
                tr.to.name(),
                tr.reason
            ));
        }
        if let Some(p) = out.policy {
            predicted += 1;
            abs_err[0] += f64::from((p.steer - rec.steer).abs());
            abs_err[1] += f64::from((p.throttle - rec.throttle).abs());
            abs_err[2] += f64::from((p.brake - rec.brake).abs());
        }
        let us = |d: std::time::Duration| d.as_secs_f64() * 1e6;
        let line = json!({
            "frame": i,
            "time": t as f64 / 1e6,
            "command": out.command.name(),
            "state": out.state.to_array(),
            "raw": out.policy.map(|p| json!({"steer": p.steer, "throttle": p.throttle, "brake": p.brake, "stop": p.stop})),
            "ccm_next_speed": out.ccm_next_speed,
            "guarded": {"steer": g.command.steer(), "throttle": g.command.throttle(), "brake": g.command.brake(), "engaged": g.command.engaged()},
            "mode": g.mode.name(),
            "faults": g.faults.names().collect::<Vec<_>>(),
            "interventions": Interventions::ALL.iter().filter(|(iv, _)| g.interventions.contains(*iv)).map(|(_, n)| *n).collect::<Vec<_>>(),
            "transition": g.transition.map(|tr| format!("{} -> {}", tr.from.name(), tr.to.name())),
            "inertia_event": g.inertia_event,
            "latency_us": {
                "tick": latency_us,
                "preprocess": out.policy.map(|p| us(p.timings.preprocess)),
                "backbone": out.policy.map(|p| us(p.timings.backbone)),
                "stage1": out.policy.map(|p| us(p.timings.stage1)),
                "stage2": out.policy.map(|p| us(p.timings.stage2)),
            },
        });
        writeln!(telemetry, "{line}").context("telemetry.jsonl: write failed")?;
    }
    telemetry.flush().context("telemetry.jsonl: write failed")?;
    let log_path = dir.join("can.log");
    std::fs::write(&log_path, &can_log)
        .with_context(|| format!("{}: cannot write", log_path.display()))?;

    // Summary.
    let mut sorted = latencies.clone();
    sorted.sort_by(f64::total_cmp);
    let mut s = String::new();
    let n = episode.frames.len();
    let _ = writeln!(
        s,
        "replay of {} ({} frames at {} fps) with {}",
        episode.root.display(),
        n,
        episode.fps,
        a.bundle.display()
    );
    let _ = writeln!(s, "  {:<40} {}", "ticks", rt.controller().ticks);
    let _ = writeln!(
        s,
        "  {:<40} {:.2} / {:.2}",
        "tick latency p50 / p99 (ms)",
        percentile(&sorted, 50.0),
        percentile(&sorted, 99.0)
    );
    let _ = writeln!(
        s,
        "  {:<40} {} (deadline {} ms)",
        "deadline misses", misses, cfg.timeouts.deadline_ms
    );
    let _ = writeln!(
        s,
        "  {:<40} {}",
        "camera frame gaps",
        rt.controller().frame_gaps
    );
    let _ = writeln!(
        s,
        "  {:<40} accepted {}, rejected {}, lost {}",
        "CAN RX frames",
        rt.rx().accepted,
        rt.rx().rejects.total(),
        rt.rx().rejects.lost
    );
    let vs = vehicle.stats();
    if vs.refused > 0 {
        anyhow::bail!(
            "the vehicle side refused {} frame(s) of the recording ({})",
            vs.refused,
            vs.last_error
                .map_or_else(|| "no reason kept".into(), |e| e.to_string())
        );
    }
    let _ = writeln!(
        s,
        "  {:<40} {} ({} with a value clamped to its signal)",
        "CAN vehicle frames", vs.sent, vs.clamped
    );
    let tx = rt.tx_stats();
    let _ = writeln!(
        s,
        "  {:<40} {} (drive command {}, status {})",
        "CAN TX frames", tx_frames, tx.drive_frames, tx.status_frames
    );
    for (k, (_, name)) in Interventions::ALL.iter().enumerate() {
        let _ = writeln!(
            s,
            "  {:<40} {}",
            format!("guard intervention: {name} (ticks)"),
            tally.interventions[k]
        );
    }
    for (k, (_, name)) in Faults::ALL.iter().enumerate() {
        if tally.faults[k] > 0 {
            let _ = writeln!(
                s,
                "  {:<40} {}",
                format!("fault: {name} (ticks)"),
                tally.faults[k]
            );
        }
    }
    let _ = writeln!(s, "  {:<40} {}", "inertia events", tally.inertia_events);
    let p = predicted.max(1) as f64;
    let _ = writeln!(
        s,
        "  {:<40} steer {:.4}, throttle {:.4}, brake {:.4} ({} frames)",
        "offline MAE vs recorded controls",
        abs_err[0] / p,
        abs_err[1] / p,
        abs_err[2] / p,
        predicted
    );
    let _ = writeln!(s, "  transitions:");
    for t in &transitions {
        let _ = writeln!(s, "    {t}");
    }
    let _ = writeln!(
        s,
        "  outputs: {} and {}",
        a.out.join("can.log").display(),
        a.out.join("telemetry.jsonl").display()
    );
    std::fs::write(dir.join("summary.txt"), &s)
        .with_context(|| format!("{}: cannot write", dir.join("summary.txt").display()))?;
    out.commit()?;
    print!("{s}");
    Ok(())
}
