//! `statedrive run`: the live loop on a vehicle computer.
//!
//! Frames from a camera source drive the loop (newest wins); vehicle inputs
//! come from SocketCAN through the receive thread's queue; the drive command
//! (the latest guarded one) and the status heartbeat go out at their DBC
//! cycle times, on a fixed schedule. Without `--can` the file backend is used:
//! commands are written as a candump log (`--can-log`) and nothing is
//! received, so the guard never engages; each frame is written to the log
//! as it is sent (unbuffered), so a killed process loses none. Real-time
//! steps are optional flags, each reported at start. SIGINT, SIGTERM,
//! SIGHUP and SIGQUIT end the loop; once the bus is open, every way out of
//! the loop (a signal, a failed camera, a heap that overflowed at warm-up,
//! any error) sends the final safe command (disengaged, zeros) before exit.
//! A camera that closes, errors, stalls or never delivers its first frame
//! and a bus that fails are log lines and guard faults (the fault set is
//! logged whenever it changes); the loop then keeps sending safe commands
//! until the guard has left control, and exits with an error naming the
//! cause.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};

use statedrive::Runtime;
use statedrive::control::clock::{MonotonicClock, now_us};
use statedrive::control::config::VehicleConfig;
use statedrive::control::guard::Faults;
use statedrive::driver::{CameraFailure, Driver, Engage};
use statedrive::io::bus::{RawBus, RxThread, SocketCanBus};
use statedrive::io::camera::{self, CameraError};
use statedrive::io::rt;
use statedrive::model::contract::Command;
use statedrive::model::policy::{Policy, branch_steer, scripted_by_branch};
use statedrive::model::tract_policy::{Startup, TractPolicy};
use statedrive_can::candump;
use statedrive_can::database::Database;
use statedrive_can::frame::CanFrame;
use statedrive_can::mapping::VehicleMapping;

use crate::interface::VehicleArgs;

/// `statedrive run` arguments.
#[derive(clap::Args)]
pub struct RunArgs {
    /// The bundle folder (not needed with `--policy scripted:…`).
    #[arg(long, required_unless_present = "policy")]
    pub bundle: Option<PathBuf>,
    /// `scripted:THROTTLE` replaces the model by fixed outputs (go, that
    /// throttle, a steer per branch so the branch shows on the bus): for
    /// hardware-in-the-loop tests of timing and protocol where emulation
    /// cannot run the model at camera rate.
    #[arg(long)]
    pub policy: Option<String>,
    /// Camera source: raw:PATH:WxH@FPS (RGB24; PATH - is stdin), v4l:DEVICE:WxH@FPS[:FORMAT]
    /// (FORMAT rgb24, bgr24, yuyv, uyvy or mjpeg), png:DIR@FPS, episode:DIR.
    #[arg(long)]
    pub camera: String,
    /// SocketCAN interface (can0, vcan0); without it, the file backend.
    #[arg(long)]
    pub can: Option<String>,
    /// File backend: the candump log commands are written to.
    #[arg(long, default_value = "statedrive-can.log")]
    pub can_log: PathBuf,
    /// The vehicle: config, DBC and mapping.
    #[command(flatten)]
    pub vehicle: VehicleArgs,
    /// Ask to engage once, as soon as the guard allows (there is no engage
    /// button on the default interface).
    #[arg(long)]
    pub engage: bool,
    /// mlockall at start.
    #[arg(long)]
    pub mlock: bool,
    /// SCHED_FIFO priority (1-99) for the loop thread.
    #[arg(long)]
    pub fifo: Option<i32>,
    /// Pin the loop thread to this CPU.
    #[arg(long)]
    pub cpu: Option<usize>,
    /// Flush denormals to zero on the loop thread.
    #[arg(long)]
    pub flush_denormals: bool,
    /// Refuse to start when a requested real-time step (--mlock, --fifo,
    /// --cpu, --flush-denormals) cannot be set, instead of warning: for the
    /// vehicle, where a missing LimitMEMLOCK or LimitRTPRIO must not go
    /// unnoticed.
    #[arg(long)]
    pub require_rt: bool,
    /// Stop after this many camera frames (tests, demos).
    #[arg(long)]
    pub max_frames: Option<u64>,
}

enum Tx {
    Can(SocketCanBus),
    /// The file backend: one unbuffered write per frame, so a process that
    /// is killed loses no frame it sent.
    File(std::fs::File),
}

impl Tx {
    fn send(&mut self, f: &CanFrame) -> Result<()> {
        match self {
            Tx::Can(bus) => bus.write(f).map_err(anyhow::Error::from),
            Tx::File(w) => {
                let t = SystemTime::now()
                    .duration_since(UNIX_EPOCH)
                    .unwrap_or_default();
                let mut line = heapless::String::<80>::new();
                let _ = candump::write_frame(&mut line, f, t.as_micros() as u64, "file0");
                let _ = line.push('\n');
                w.write_all(line.as_bytes())
                    .context("--can-log: write failed")
            }
        }
    }
}

/// Log a real-time step; a failed one is also added to `failed`.
fn report(step: rt::Step, failed: &mut Vec<String>) {
    match step.result {
        Ok(d) => log::info!("real-time: {}: {d}", step.name),
        Err(e) => {
            log::warn!("real-time: {}: not set: {e}", step.name);
            failed.push(format!("{}: {e}", step.name));
        }
    }
}

pub fn run(args: RunArgs) -> Result<()> {
    let mut failed = Vec::new();
    report(rt::install_shutdown_signals(), &mut failed);
    if args.mlock {
        report(rt::lock_memory(), &mut failed);
    }
    if let Some(p) = args.fifo {
        if !(1..=99).contains(&p) {
            bail!("--fifo {p}: a SCHED_FIFO priority is 1 to 99");
        }
        report(rt::fifo_priority(p), &mut failed);
    }
    if let Some(cpu) = args.cpu {
        report(rt::pin_to_cpu(cpu), &mut failed);
    }
    if args.flush_denormals {
        report(rt::flush_denormals(), &mut failed);
    }
    if args.require_rt && !failed.is_empty() {
        bail!(
            "--require-rt: {} (under systemd: LimitMEMLOCK=infinity for --mlock, LimitRTPRIO for --fifo)",
            failed.join("; ")
        );
    }
    let (cfg, db, map) = args.vehicle.load()?;
    if cfg.memory.heap_mb > 0 {
        let t = std::time::Instant::now();
        crate::HEAP.reserve(cfg.memory.heap_mb)?;
        log::info!(
            "memory: fixed heap of {} MiB reserved and pre-faulted (TLSF) in {:.0} ms",
            cfg.memory.heap_mb,
            t.elapsed().as_secs_f64() * 1e3
        );
    } else {
        log::info!("memory: system allocator ([memory] heap_mb = 0)");
    }
    let cam = camera::open(&args.camera)?;
    let (w, h) = cam.size();
    match args.policy.as_deref() {
        None | Some("model") => {
            crate::threads::configure(cfg.policy.threads, args.cpu)?;
            let dir = args
                .bundle
                .as_deref()
                .context("--bundle is needed to run the model")?;
            let (_bundle, policy) = TractPolicy::load(dir, w, h)?;
            log_startup(policy.startup());
            drive(&args, cfg, db, map, cam, policy)
        }
        Some(spec) => {
            let throttle: f32 = spec
                .strip_prefix("scripted:")
                .and_then(|t| t.parse().ok())
                .filter(|t: &f32| (0.0..=1.0).contains(t))
                .with_context(|| {
                    format!("--policy {spec:?}: expected model or scripted:THROTTLE (0 to 1)")
                })?;
            log::info!(
                "policy: scripted (go, throttle {throttle}, steer by branch: {}), no model",
                Command::ALL
                    .iter()
                    .map(|&c| format!("{} {}", c.name(), branch_steer(c)))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            let policy = scripted_by_branch(throttle);
            drive(&args, cfg, db, map, cam, policy)
        }
    }
}

/// The policy's start-up, part by part, and since the process began.
fn log_startup(s: &Startup) {
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    for p in &s.parts {
        log::info!(
            "start-up: {}: load {:.1} ms, declutter {:.1} ms, optimise {:.1} ms, plan {:.1} ms, warm-up {:.1} ms",
            p.path,
            ms(p.plan.load),
            ms(p.plan.declutter),
            ms(p.plan.optimise),
            ms(p.plan.plan),
            ms(p.warm_up)
        );
    }
    let plan = s.plan();
    log::info!(
        "start-up: policy ready {:.0} ms after process start: bundle checked {:.0} ms, \
         planned {:.0} ms (load {:.0}, declutter {:.0}, optimise {:.0}, plan {:.0}), spawned {:.1} ms, warm-up {:.0} ms",
        since_start_ms(),
        ms(s.open),
        ms(plan.total()),
        ms(plan.load),
        ms(plan.declutter),
        ms(plan.optimise),
        ms(plan.plan),
        ms(s.spawn),
        ms(s.warm_up())
    );
}

/// Milliseconds since `main` began.
fn since_start_ms() -> f64 {
    crate::STARTED
        .get()
        .map_or(0.0, |t| t.elapsed().as_secs_f64() * 1e3)
}

/// The live loop: the camera, the receive thread and the transmit socket
/// (or the file backend) around one [`Runtime`] on the monotonic clock.
fn drive<P: Policy>(
    args: &RunArgs,
    cfg: VehicleConfig,
    db: Database,
    map: VehicleMapping,
    mut cam: Box<dyn camera::FrameSource>,
    policy: P,
) -> Result<()> {
    let (w, h) = cam.size();
    let clock = MonotonicClock::new();
    let engage = if args.engage {
        Engage::Once
    } else {
        Engage::Never
    };
    let mut driver = Driver::new(Runtime::new(policy, cfg, db, map, (w, h)), engage);
    let rt = driver.runtime();
    // Kernel filters for exactly the messages of the RX-check table.
    let filters: Vec<(u32, bool)> = rt.rx().table().iter().map(|r| (r.id, r.extended)).collect();
    let (mut rx_thread, mut tx) = match &args.can {
        Some(iface) => {
            let (db, map) = (rt.rx().database(), rt.rx().mapping());
            let rx_bus =
                crate::interface::open_bus(db, map, iface, &filters, Duration::from_millis(5))?;
            let tx_bus = crate::interface::open_bus(db, map, iface, &[], Duration::from_millis(5))?;
            log::info!(
                "CAN: SocketCAN on {iface}, receiving {} message(s)",
                filters.len()
            );
            (Some(RxThread::spawn(rx_bus, clock)?), Tx::Can(tx_bus))
        }
        None => {
            let f = std::fs::File::create(&args.can_log)
                .with_context(|| format!("{}: cannot create", args.can_log.display()))?;
            log::info!(
                "CAN: file backend, commands to {} (no input: the guard will not engage)",
                args.can_log.display()
            );
            (None, Tx::File(f))
        }
    };
    // From here on the bus is open: whatever ends the loop (a signal, a
    // failed camera, an error), the final safe command goes out.
    let mut frames = 0u64;
    let result = drive_loop(
        args,
        &cfg,
        &mut driver,
        &mut cam,
        rx_thread.as_mut(),
        &mut tx,
        &clock,
        &mut frames,
    );

    // Final safe command: disengaged, zeros.
    let (last, tr) = driver.runtime_mut().shutdown();
    let rt = driver.runtime();
    if let Some(tr) = tr {
        log::info!("guard: {} -> {} (shutdown)", tr.from.name(), tr.to.name());
    }
    let sent = match last {
        Some(f) => tx.send(&f).context("final safe command"),
        None => Ok(()),
    };
    if let Some(t) = rx_thread.as_mut() {
        t.shutdown();
    }
    let ctl = rt.controller();
    log::info!(
        "stopped after {frames} frame(s), {} dropped by the camera, {} deadline miss(es), RX accepted {} rejected {}; \
         TX {} drive command(s), {} status, {} slot(s) skipped, {} with a value clamped; heap peak {} KiB, {} overflow(s)",
        cam.dropped(),
        ctl.deadline_misses,
        rt.rx().accepted,
        rt.rx().rejects.total(),
        rt.tx_stats().drive_frames,
        rt.tx_stats().status_frames,
        rt.tx_stats().skipped_slots,
        rt.tx_stats().clamped_frames,
        crate::HEAP.peak() >> 10,
        crate::HEAP.overflows()
    );
    // The loop's own error first: it is why the process stops.
    result.and(sent)
}

/// The clock's time of a frame: its capture where the source stamped it
/// (never later than now), else now.
fn frame_time(captured: Option<std::time::Instant>, clock: &MonotonicClock) -> u64 {
    let now = now_us(clock);
    captured.map_or(now, |t| clock.us_at(t).min(now))
}

/// The loop proper, until a signal, `--max-frames`, a failed camera once
/// the guard has left control, or an error; counts camera frames in
/// `frames`. The fault and engage policies are the driver's; this loop
/// waits on the camera, drains the receive thread, sends and logs.
#[allow(clippy::too_many_arguments)]
fn drive_loop<P: Policy>(
    args: &RunArgs,
    cfg: &VehicleConfig,
    driver: &mut Driver<P>,
    cam: &mut Box<dyn camera::FrameSource>,
    mut rx_thread: Option<&mut RxThread>,
    tx: &mut Tx,
    clock: &MonotonicClock,
    frames: &mut u64,
) -> Result<()> {
    let (w, h) = cam.size();
    let (drive_us, status_us) = driver.runtime().tx_periods_us();
    let camera_timeout = Duration::from_millis(u64::from(cfg.timeouts.camera_ms));
    log::info!(
        "loop: camera {w}x{h} from {}, drive every {} ms, status every {} ms",
        args.camera,
        drive_us / 1000,
        status_us / 1000
    );

    // The camera's own error, for the exit status.
    let mut camera_error: Option<CameraError> = None;
    let mut rejected_logged = 0u64;
    let mut faults_logged = Faults::NONE;

    while !rt::shutdown_requested() {
        if args.max_frames.is_some_and(|m| *frames >= m) {
            break;
        }
        // Wait for a camera frame until the runtime next needs to run.
        let wait = Duration::from_micros(driver.poll_at().saturating_sub(now_us(clock)))
            .min(camera_timeout);
        if driver.camera_failure().is_none() {
            match cam.next_frame(wait) {
                // A frame is as old as its capture where the source knows
                // it (a V4L2 driver's timestamp), else its arrival.
                Ok(Some(f)) => {
                    match driver.camera_frame(f.rgb, f.seq, frame_time(f.captured, clock)) {
                        Ok(()) => *frames += 1,
                        // Sources check their frame size; should one not, it
                        // is a failed camera (the driver latches it).
                        Err(e) => {
                            log::error!("{e}: the guard leaves control");
                            camera_error = Some(CameraError::Source {
                                source_name: args.camera.clone(),
                                problem: e.to_string(),
                            });
                        }
                    }
                }
                Ok(None) => {}
                Err(e) => {
                    log::error!("{e}: the guard leaves control");
                    driver.camera_failed(CameraFailure::Source(e.to_string()));
                    camera_error = Some(e);
                }
            }
        } else {
            std::thread::sleep(wait);
        }
        if let Some(t) = rx_thread.as_deref_mut() {
            while let Some(r) = t.try_recv() {
                if let Err(reason) = driver.receive(&r.frame, r.at_us) {
                    let total = driver.runtime().rx().rejects.total();
                    if total >= rejected_logged * 2 || total == 1 {
                        log::warn!(
                            "CAN RX: rejected {:#x} ({}); {total} rejected so far",
                            r.frame.id,
                            reason.name()
                        );
                        rejected_logged = total;
                    }
                }
            }
            let rise = driver.bus_trouble(t.stats.trouble());
            if rise > 0 {
                log::warn!("CAN bus: {rise} error frame(s), bus-off or socket failure(s)");
            }
        }
        let step = driver.poll(clock);
        for f in &step.poll.tx {
            if let Err(e) = tx.send(f) {
                log::warn!("CAN TX {:#x}: {e}", f.id);
            }
        }
        if step.poll.warmed_up && crate::HEAP.overflows() > 0 {
            bail!(
                "warm-up needed more than the {} MiB fixed heap ({} allocation(s) fell back to the system; \
                 peak {} MiB): raise [memory] heap_mb",
                cfg.memory.heap_mb,
                crate::HEAP.overflows(),
                crate::HEAP.peak() >> 20
            );
        }
        if let Some(tr) = step.poll.tick.and_then(|t| t.guard.transition) {
            log::info!(
                "guard: {} -> {} ({})",
                tr.from.name(),
                tr.to.name(),
                tr.reason
            );
        }
        let faults = driver.runtime().faults();
        if faults != faults_logged {
            let names: Vec<&str> = faults.names().collect();
            if names.is_empty() {
                log::info!("faults: none");
            } else {
                log::warn!("faults: {}", names.join(", "));
            }
            faults_logged = faults;
        }
        if step.first_engaged {
            log::info!(
                "start-up: first engaged tick {:.0} ms after process start (the guard's warm-up and the engage request included)",
                since_start_ms()
            );
        }
        if step.done {
            break;
        }
    }

    if rt::shutdown_requested() {
        log::info!("shutdown signal after {frames} camera frame(s)");
    }
    match camera_error {
        Some(CameraError::Closed(_)) if args.max_frames.is_none() => bail!("camera ended"),
        Some(e @ CameraError::Source { .. }) => Err(e.into()),
        _ => Ok(()),
    }
}
