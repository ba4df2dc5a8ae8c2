//! `statedrive replay`: drive a recorded CARLA100 episode through the same
//! RX path, control core, guard and TX path as the vehicle, with the file
//! CAN backend (a candump log).
//!
//! The recorded speed, driver overrides (none) and navigation command are
//! encoded with the DBC at their cycle times, with counters and checksums,
//! and go through `RxStore` as received frames; each camera frame is one
//! tick; the drive command and status heartbeat are encoded from the
//! guard's `SafeCommand` into `OUT/can.log` (candump format, both
//! directions, as a bus capture). The control core runs on the episode's
//! clock (a manual clock), so the CAN log depends only on the bundle and
//! the episode: byte-identical run to run. Measured latencies (monotonic
//! clock) go to `OUT/telemetry.jsonl` and the summary, never into the CAN
//! log; `TICK_LATENCY` in the log is the latency on the episode's clock (0).

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::json;

use statedrive::bundle::Bundle;
use statedrive::can_io::{RxStore, Status, TxEncoder};
use statedrive::clock::{ManualClock, MonotonicClock, now_us};
use statedrive::config::VehicleConfig;
use statedrive::control::{Controller, TickInput};
use statedrive::episode::Episode;
use statedrive::guard::{Faults, Interventions, Mode, Reason};
use statedrive::preprocess::Frame;
use statedrive::tract_policy::TractPolicy;
use statedrive_can::candump::{LogFrame, write_line};
use statedrive_can::database::Database;
use statedrive_can::e2e;
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::VehicleMapping;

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

/// The vehicle's config and CAN interface, shared by `replay` and `run`.
#[derive(clap::Args)]
pub struct VehicleArgs {
    /// Vehicle config (TOML); default: the documented defaults.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// DBC of the vehicle; default: the embedded statedrive.dbc.
    #[arg(long, requires = "mapping")]
    pub dbc: Option<PathBuf>,
    /// Mapping file for that DBC; default: the embedded statedrive mapping.
    #[arg(long, requires = "dbc")]
    pub mapping: Option<PathBuf>,
}

impl VehicleArgs {
    /// The config, DBC and mapping these arguments name (or the defaults).
    pub fn load(&self) -> Result<(VehicleConfig, Database, VehicleMapping)> {
        let cfg = load_config(self.config.as_deref())?;
        let (db, map) = load_interface(self.dbc.as_deref(), self.mapping.as_deref())?;
        Ok((cfg, db, map))
    }
}

/// Seconds added to the episode's clock in the CAN log (a fixed epoch, so the
/// log is reproducible).
const LOG_EPOCH_S: u64 = 1_700_000_000;

fn log_frame(out: &mut String, at_us: u64, f: &CanFrame) {
    let lf = LogFrame {
        seconds: LOG_EPOCH_S + at_us / 1_000_000,
        micros: (at_us % 1_000_000) as u32,
        interface: "replay0",
        id: f.id,
        extended: f.extended,
        remote: false,
        len: f.len,
        data: f.data,
    };
    let _ = write_line(out, &lf);
    out.push('\n');
}

fn load_interface(
    dbc: Option<&Path>,
    mapping: Option<&Path>,
) -> Result<(Database, VehicleMapping)> {
    let dbc_text = match dbc {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("{}: cannot read", p.display()))?
        }
        None => statedrive_can::STATEDRIVE_DBC.to_string(),
    };
    let db = Database::parse(&dbc_text).with_context(|| {
        dbc.map_or("embedded statedrive.dbc".into(), |p| {
            p.display().to_string()
        })
    })?;
    let map_text = match mapping {
        Some(p) => {
            std::fs::read_to_string(p).with_context(|| format!("{}: cannot read", p.display()))?
        }
        None => statedrive_can::STATEDRIVE_MAPPING.to_string(),
    };
    let map = VehicleMapping::parse(&map_text, &db).with_context(|| {
        mapping.map_or("embedded mappings/statedrive.toml".into(), |p| {
            p.display().to_string()
        })
    })?;
    Ok((db, map))
}

fn load_config(path: Option<&Path>) -> Result<VehicleConfig> {
    match path {
        None => Ok(VehicleConfig::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("{}: cannot read", p.display()))?;
            VehicleConfig::parse(&text).with_context(|| p.display().to_string())
        }
    }
}

/// A simulated vehicle's transmitter of one RX message.
struct Sender {
    message: usize,
    period_us: u64,
    next_us: u64,
    counter: u8,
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
    let first = image::open(&episode.frames[0].image)
        .with_context(|| {
            format!(
                "{}: not a readable image",
                episode.frames[0].image.display()
            )
        })?
        .to_rgb8();
    let (w, h) = (first.width() as usize, first.height() as usize);
    let bundle = Bundle::open(&a.bundle)?;
    let plans = bundle.plan()?;
    let policy = TractPolicy::new(&plans, &bundle.manifest().preprocessing, w, h)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("{}: cannot create", a.out.display()))?;

    let mut rx = RxStore::new(db.clone(), map.clone());
    let mut ctl = Controller::new(policy, cfg, &rx);
    let mut tx = TxEncoder::new();
    let clock = ManualClock::at(0);
    let mono = MonotonicClock::new();
    let dt_us = (1e6 / episode.fps).round() as u64;

    let mut senders: Vec<Sender> = map
        .rx_messages()
        .into_iter()
        .map(|m| Sender {
            message: m,
            period_us: u64::from(db.messages()[m].cycle_time_ms.unwrap_or(100)) * 1000,
            next_us: 0,
            counter: 0,
        })
        .collect();

    let mut can_log = String::new();
    let mut telemetry = std::io::BufWriter::new(
        std::fs::File::create(a.out.join("telemetry.jsonl")).with_context(|| {
            format!("{}: cannot create", a.out.join("telemetry.jsonl").display())
        })?,
    );
    let mut latencies = Vec::with_capacity(episode.frames.len());
    let mut misses = 0u64;
    let mut interventions = [0u64; Interventions::ALL.len()];
    let mut fault_ticks = [0u64; Faults::ALL.len()];
    let mut transitions = Vec::new();
    let mut inertia = 0u64;
    let mut abs_err = [0f64; 3];
    let mut predicted = 0u64;
    let mut ever_engaged = false;
    let mut tx_frames = 0u64;

    for (i, frame) in episode.frames.iter().enumerate() {
        let t = i as u64 * dt_us;
        // The simulated vehicle sends everything due up to this tick.
        for s in senders.iter_mut() {
            while s.next_us <= t {
                let m = &db.messages()[s.message];
                let mut data = [0u8; 8];
                let payload = &mut data[..usize::from(m.dlc)];
                if map.speed.message == s.message {
                    let _ = map.speed.write(&db, payload, f64::from(frame.speed));
                }
                if map.nav_command.message == s.message
                    && let Some(v) = map.nav_value(frame.directions)
                {
                    let _ = map.nav_command.write_dbc(&db, payload, v as f64);
                }
                e2e::protect(m, payload, s.counter);
                s.counter = s.counter.wrapping_add(1);
                if let Some(f) = CanFrame::new(m.id, m.extended, payload) {
                    log_frame(&mut can_log, s.next_us, &f);
                    let _ = rx.handle(&f, s.next_us);
                }
                s.next_us += s.period_us;
            }
        }
        clock.set(t);
        let img = image::open(&frame.image)
            .with_context(|| format!("{}: not a readable image", frame.image.display()))?
            .to_rgb8();
        if (img.width() as usize, img.height() as usize) != (w, h) {
            anyhow::bail!(
                "{}: {}x{}, the episode's first frame is {w}x{h}",
                frame.image.display(),
                img.width(),
                img.height()
            );
        }
        let input = TickInput {
            frame: Frame {
                width: w,
                height: h,
                rgb: img.as_raw(),
            },
            frame_seq: i as u64,
            frame_at_us: t,
            engage_request: !ever_engaged,
            io_faults: statedrive::guard::Faults::NONE,
        };
        let t0 = now_us(&mono);
        let out = ctl.step(&rx, &input, now_us(&clock));
        let latency_us = now_us(&mono) - t0;
        // On the episode's clock the tick takes no time: no overrun there.
        ctl.finish_tick(0);
        latencies.push(latency_us as f64 / 1e3);
        if latency_us > u64::from(cfg.timeouts.deadline_ms) * 1000 {
            misses += 1;
        }
        let g = out.guard;
        ever_engaged |= g.mode == Mode::Engaged;
        if let Some(f) = tx.drive(&db, &map, &g.command) {
            log_frame(&mut can_log, t, &f);
            tx_frames += 1;
        }
        let status = Status::new(g.mode, g.faults, 0.0, ctl.deadline_misses);
        if let Some(f) = tx.status(&db, &map, &status) {
            log_frame(&mut can_log, t, &f);
            tx_frames += 1;
        }
        for (k, (iv, _)) in Interventions::ALL.iter().enumerate() {
            interventions[k] += u64::from(g.interventions.contains(*iv));
        }
        for (k, (f, _)) in Faults::ALL.iter().enumerate() {
            fault_ticks[k] += u64::from(g.faults.contains(*f));
        }
        inertia += u64::from(g.inertia_event);
        if let Some(tr) = g.transition {
            let why = match tr.reason {
                Reason::EngageRequested => "engage_requested".to_string(),
                Reason::DriverOverride => "driver_override".to_string(),
                Reason::SoftDisableComplete => "soft_disable_complete".to_string(),
                Reason::Shutdown => "shutdown".to_string(),
                Reason::Fault(f) => f.names().collect::<Vec<_>>().join("+"),
            };
            transitions.push(format!(
                "tick {i}: {} -> {} ({why})",
                tr.from.name(),
                tr.to.name()
            ));
        }
        if let Some(p) = out.policy {
            predicted += 1;
            abs_err[0] += f64::from((p.steer - frame.steer).abs());
            abs_err[1] += f64::from((p.throttle - frame.throttle).abs());
            abs_err[2] += f64::from((p.brake - frame.brake).abs());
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
    let log_path = a.out.join("can.log");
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
    let _ = writeln!(s, "  {:<40} {}", "ticks", n);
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
    let _ = writeln!(s, "  {:<40} {}", "camera frame gaps", ctl.frame_gaps);
    let _ = writeln!(
        s,
        "  {:<40} accepted {}, rejected {}, lost {}",
        "CAN RX frames",
        rx.accepted,
        rx.rejects.total(),
        rx.rejects.lost
    );
    let _ = writeln!(s, "  {:<40} {}", "CAN TX frames", tx_frames);
    for (k, (_, name)) in Interventions::ALL.iter().enumerate() {
        let _ = writeln!(
            s,
            "  {:<40} {}",
            format!("guard intervention: {name} (ticks)"),
            interventions[k]
        );
    }
    for (k, (_, name)) in Faults::ALL.iter().enumerate() {
        if fault_ticks[k] > 0 {
            let _ = writeln!(
                s,
                "  {:<40} {}",
                format!("fault: {name} (ticks)"),
                fault_ticks[k]
            );
        }
    }
    let _ = writeln!(s, "  {:<40} {}", "inertia events", inertia);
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
        log_path.display(),
        a.out.join("telemetry.jsonl").display()
    );
    print!("{s}");
    std::fs::write(a.out.join("summary.txt"), &s)
        .with_context(|| format!("{}: cannot write", a.out.join("summary.txt").display()))?;
    Ok(())
}
