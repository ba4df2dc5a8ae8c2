//! Replay: a recorded CARLA100 episode as the vehicle side of the lockstep
//! loop ([`crate::driver::lockstep`]), and what comes of it: the CAN log,
//! the per-tick telemetry and the summary.
//!
//! The recorded speed, driver overrides (none) and navigation command go
//! out from the vehicle-side sender ([`VehicleSender`]: each message at its
//! DBC cycle time, with counters and checksums); each camera frame arrives
//! at its time on the episode's clock (`1/fps` apart); the drive command and
//! the status heartbeat go out on the runtime's own schedule. The replay
//! covers `[0, frames / fps)` and engages once ([`Engage::Once`]). Every
//! frame, both directions, goes in time order into the CAN log (candump
//! format, a fixed epoch), which therefore depends only on the bundle and
//! the episode. The poll's wall-clock duration goes to the telemetry and
//! the summary, never into the CAN log. With [`Explain`], the attention
//! maps of every N-th policy tick are drawn on the frame they ran on.
//!
//! Owns the episode's loop state and its statistics ([`ReplaySummary`],
//! whose `Display` is `summary.txt`); reads each frame's PNG as it comes
//! (replay is a tool, not the vehicle's tick) and writes telemetry lines to
//! the writer it is given. Never panics; every error names the file.

use core::ops::ControlFlow;
use std::path::PathBuf;

use serde_json::json;
use statedrive_can::candump;
use statedrive_can::frame::CanFrame;
use statedrive_can::vehicle::{SenderStats, Tamper, VehicleSender, VehicleSignals};

use crate::Runtime;
use crate::control::TickOutput;
use crate::control::guard::{Faults, GuardTally, Interventions};
use crate::driver::{Driver, Engage, Input, Vehicle, lockstep};
use crate::io::camera::{CameraError, RgbImage};
use crate::io::carla100::Episode;
use crate::model::policy::Policy;

/// µs added to the episode's clock in the CAN log (a fixed epoch, so the
/// log is reproducible).
pub const LOG_EPOCH_US: u64 = 1_700_000_000_000_000;

/// Why a replay stopped.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    /// A frame's image would not load.
    #[error(transparent)]
    Image(#[from] CameraError),
    /// A frame's image has another size than the episode's first.
    #[error("{path}: {got_w}x{got_h}, the episode's first frame is {w}x{h}")]
    Size {
        /// The image.
        path: PathBuf,
        /// Its width.
        got_w: usize,
        /// Its height.
        got_h: usize,
        /// The first frame's width.
        w: usize,
        /// The first frame's height.
        h: usize,
    },
    /// The telemetry or an explanation could not be written.
    #[error("write failed: {0}")]
    Telemetry(std::io::Error),
    /// The vehicle side refused frames of the recording (a value its DBC
    /// cannot encode).
    #[error("the vehicle side refused {count} frame(s) of the recording ({reason})")]
    Refused {
        /// Frames refused.
        count: u64,
        /// The last reason.
        reason: String,
    },
}

/// The attention maps of every `every`-th tick that ran the policy, drawn
/// on the frame it ran on ([`crate::explain::draw_both`]) and handed to
/// `sink` with the frame's number (the caller writes them).
pub struct Explain<'a> {
    /// Draw every this many policy ticks (1: all).
    pub every: usize,
    /// Where the model's input lies in the episode's frames (the policy's).
    pub view: crate::explain::View,
    /// The model has its stop/go stage (two maps).
    pub two_stage: bool,
    /// Where each picture goes: `(frame, pixels of 2·width × height)`.
    pub sink: &'a mut dyn FnMut(usize, &[u8]) -> std::io::Result<()>,
}

/// What a replay did: `summary.txt` is its `Display`.
#[derive(Debug, Clone)]
pub struct ReplaySummary {
    /// The episode folder.
    pub episode: PathBuf,
    /// Its frames.
    pub frames: usize,
    /// Its frame rate.
    pub fps: f64,
    /// The bundle, as given.
    pub bundle: String,
    /// Ticks run.
    pub ticks: u64,
    /// Each tick's poll, wall clock, ms, in order.
    pub latencies_ms: Vec<f64>,
    /// Polls over the deadline.
    pub deadline_misses: u64,
    /// The deadline, ms.
    pub deadline_ms: u32,
    /// Camera frame gaps the control core saw.
    pub frame_gaps: u64,
    /// CAN RX frames accepted, rejected, lost.
    pub rx: (u64, u64, u64),
    /// The vehicle side's frames.
    pub vehicle: SenderStats,
    /// CAN TX frames: all, drive commands, status.
    pub tx: (u64, u64, u64),
    /// The guard over the run.
    pub tally: GuardTally,
    /// Mean absolute error of the policy's raw controls against the
    /// recorded ones (steer, throttle, brake), over `predicted` frames.
    pub mae: [f64; 3],
    /// Ticks with a policy output.
    pub predicted: u64,
    /// The guard's transitions, as `tick I: FROM -> TO (REASON)`.
    pub transitions: Vec<String>,
}

/// A percentile of sorted values (nearest rank; NaN when empty).
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((p / 100.0) * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

impl core::fmt::Display for ReplaySummary {
    fn fmt(&self, s: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let mut sorted = self.latencies_ms.clone();
        sorted.sort_by(f64::total_cmp);
        writeln!(
            s,
            "replay of {} ({} frames at {} fps) with {}",
            self.episode.display(),
            self.frames,
            self.fps,
            self.bundle
        )?;
        writeln!(s, "  {:<40} {}", "ticks", self.ticks)?;
        writeln!(
            s,
            "  {:<40} {:.2} / {:.2}",
            "tick latency p50 / p99 (ms)",
            percentile(&sorted, 50.0),
            percentile(&sorted, 99.0)
        )?;
        writeln!(
            s,
            "  {:<40} {} (deadline {} ms)",
            "deadline misses", self.deadline_misses, self.deadline_ms
        )?;
        writeln!(s, "  {:<40} {}", "camera frame gaps", self.frame_gaps)?;
        writeln!(
            s,
            "  {:<40} accepted {}, rejected {}, lost {}",
            "CAN RX frames", self.rx.0, self.rx.1, self.rx.2
        )?;
        writeln!(
            s,
            "  {:<40} {} ({} with a value clamped to its signal)",
            "CAN vehicle frames", self.vehicle.sent, self.vehicle.clamped
        )?;
        writeln!(
            s,
            "  {:<40} {} (drive command {}, status {})",
            "CAN TX frames", self.tx.0, self.tx.1, self.tx.2
        )?;
        for (k, (_, name)) in Interventions::ALL.iter().enumerate() {
            writeln!(
                s,
                "  {:<40} {}",
                format!("guard intervention: {name} (ticks)"),
                self.tally.interventions[k]
            )?;
        }
        for (k, (_, name)) in Faults::ALL.iter().enumerate() {
            if self.tally.faults[k] > 0 {
                writeln!(
                    s,
                    "  {:<40} {}",
                    format!("fault: {name} (ticks)"),
                    self.tally.faults[k]
                )?;
            }
        }
        writeln!(
            s,
            "  {:<40} {}",
            "inertia events", self.tally.inertia_events
        )?;
        writeln!(
            s,
            "  {:<40} steer {:.4}, throttle {:.4}, brake {:.4} ({} frames)",
            "offline MAE vs recorded controls",
            self.mae[0],
            self.mae[1],
            self.mae[2],
            self.predicted
        )?;
        writeln!(s, "  transitions:")?;
        for t in &self.transitions {
            writeln!(s, "    {t}")?;
        }
        Ok(())
    }
}

/// The episode as the lockstep loop's vehicle side.
struct Recording<'e, 'w> {
    episode: &'e Episode,
    size: (usize, usize),
    sender: VehicleSender,
    dt_us: u64,
    next_frame: usize,
    frame: usize,
    can_log: &'w mut String,
    telemetry: &'w mut dyn std::io::Write,
    deadline_us: u64,
    latencies_ms: Vec<f64>,
    misses: u64,
    transitions: Vec<String>,
    abs_err: [f64; 3],
    predicted: u64,
    tx_frames: u64,
    write_error: Option<std::io::Error>,
    explain: Option<Explain<'w>>,
    /// The frame the last camera frame was, kept for the explanations.
    last_rgb: Vec<u8>,
}

fn log_frame(out: &mut String, at_us: u64, f: &CanFrame) {
    let _ = candump::write_frame(out, f, LOG_EPOCH_US + at_us, "replay0");
    out.push('\n');
}

impl Vehicle for Recording<'_, '_> {
    type Error = ReplayError;

    fn next_event_us(&self) -> u64 {
        let frame = if self.next_frame < self.episode.frames.len() {
            self.next_frame as u64 * self.dt_us
        } else {
            u64::MAX
        };
        frame.min(self.sender.next_due_us())
    }

    fn step(
        &mut self,
        t: u64,
        send: &mut dyn FnMut(Input<'_>),
    ) -> Result<ControlFlow<()>, ReplayError> {
        if let Some(e) = self.write_error.take() {
            return Err(ReplayError::Telemetry(e));
        }
        // The frame whose time covers t: the vehicle reports its speed and
        // command.
        let n = self.episode.frames.len();
        let i = ((t / self.dt_us.max(1)) as usize).min(n.saturating_sub(1));
        self.frame = i;
        let Some(rec) = self.episode.frames.get(i) else {
            return Ok(ControlFlow::Break(()));
        };
        let signals = VehicleSignals {
            speed: f64::from(rec.speed),
            nav: rec.directions,
            ..VehicleSignals::default()
        };
        let log = &mut *self.can_log;
        self.sender
            .poll(t, &signals, |_| Tamper::default(), &mut |f| {
                log_frame(log, t, &f);
                send(Input::Can(&f));
            });
        if self.next_frame < n && t == self.next_frame as u64 * self.dt_us {
            let img = RgbImage::load(&rec.image)?;
            if (img.width, img.height) != self.size {
                return Err(ReplayError::Size {
                    path: rec.image.clone(),
                    got_w: img.width,
                    got_h: img.height,
                    w: self.size.0,
                    h: self.size.1,
                });
            }
            send(Input::Camera {
                rgb: &img.rgb,
                seq: i as u64,
            });
            if self.explain.is_some() {
                self.last_rgb = img.rgb;
            }
            self.next_frame += 1;
        }
        Ok(ControlFlow::Continue(()))
    }

    fn receive(&mut self, t: u64, f: &CanFrame) {
        log_frame(self.can_log, t, f);
        self.tx_frames += 1;
    }

    fn tick(&mut self, t: u64, out: &TickOutput, latency_us: u64) {
        let i = self.frame;
        let rec = &self.episode.frames[i.min(self.episode.frames.len() - 1)];
        self.latencies_ms.push(latency_us as f64 / 1e3);
        if latency_us > self.deadline_us {
            self.misses += 1;
        }
        let g = out.guard;
        if let Some(tr) = g.transition {
            self.transitions.push(format!(
                "tick {i}: {} -> {} ({})",
                tr.from.name(),
                tr.to.name(),
                tr.reason
            ));
        }
        if let (Some(p), Some(ex)) = (&out.policy, self.explain.as_mut())
            && self.predicted.is_multiple_of(ex.every.max(1) as u64)
            && self.write_error.is_none()
        {
            let pic = crate::explain::draw_both(
                &self.last_rgb,
                self.size,
                &ex.view,
                p,
                out.command,
                ex.two_stage,
            );
            if let Err(e) = (ex.sink)(i, &pic) {
                self.write_error = Some(e);
            }
        }
        if let Some(p) = out.policy {
            self.predicted += 1;
            self.abs_err[0] += f64::from((p.steer - rec.steer).abs());
            self.abs_err[1] += f64::from((p.throttle - rec.throttle).abs());
            self.abs_err[2] += f64::from((p.brake - rec.brake).abs());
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
        if self.write_error.is_none()
            && let Err(e) = writeln!(self.telemetry, "{line}")
        {
            self.write_error = Some(e);
        }
    }
}

/// Replay `episode` (frames of `size`) through `rt`: the CAN log into
/// `can_log`, a telemetry line per tick into `telemetry`, with `explain`
/// the attention pictures; `bundle` names the bundle in the summary.
pub fn replay<'w, P: Policy>(
    rt: Runtime<P>,
    episode: &Episode,
    size: (usize, usize),
    bundle: &str,
    can_log: &'w mut String,
    telemetry: &'w mut dyn std::io::Write,
    explain: Option<Explain<'w>>,
) -> Result<ReplaySummary, ReplayError> {
    let deadline_ms = rt.config().timeouts.deadline_ms;
    let (db, map) = (rt.rx().database().clone(), rt.rx().mapping().clone());
    let mut driver = Driver::new(rt, Engage::Once);
    let n = episode.frames.len();
    let dt_us = ((1e6 / episode.fps).round() as u64).max(1);
    let mut rec = Recording {
        episode,
        size,
        sender: VehicleSender::new(db, map),
        dt_us,
        next_frame: 0,
        frame: 0,
        can_log,
        telemetry,
        deadline_us: u64::from(deadline_ms) * 1000,
        latencies_ms: Vec::with_capacity(n),
        misses: 0,
        transitions: Vec::new(),
        abs_err: [0.0; 3],
        predicted: 0,
        tx_frames: 0,
        write_error: None,
        explain,
        last_rgb: Vec::new(),
    };
    lockstep(&mut driver, &mut rec, n as u64 * dt_us)?;
    if let Some(e) = rec.write_error.take() {
        return Err(ReplayError::Telemetry(e));
    }
    let vs = rec.sender.stats();
    if vs.refused > 0 {
        return Err(ReplayError::Refused {
            count: vs.refused,
            reason: vs
                .last_error
                .map_or_else(|| "no reason kept".into(), |e| e.to_string()),
        });
    }
    let rt = driver.runtime();
    let tx = rt.tx_stats();
    let p = rec.predicted.max(1) as f64;
    Ok(ReplaySummary {
        episode: episode.root.clone(),
        frames: n,
        fps: episode.fps,
        bundle: bundle.to_string(),
        ticks: rt.controller().ticks,
        latencies_ms: rec.latencies_ms,
        deadline_misses: rec.misses,
        deadline_ms,
        frame_gaps: rt.controller().frame_gaps,
        rx: (
            rt.rx().accepted,
            rt.rx().rejects.total(),
            rt.rx().rejects.lost,
        ),
        vehicle: vs,
        tx: (rec.tx_frames, tx.drive_frames, tx.status_frames),
        tally: *driver.tally(),
        mae: rec.abs_err.map(|e| e / p),
        predicted: rec.predicted,
        transitions: rec.transitions,
    })
}
