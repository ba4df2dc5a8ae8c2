//! `statedrive sim`: the vehicle simulator on a real CAN bus (vcan or CAN).
//! Built with the `sim` feature only: the vehicle binary does not carry it.
//!
//! Puts `statedrive::sim::VehicleSim` on SocketCAN: every millisecond it
//! sends what is due, reads what the runtime sent, integrates the vehicle;
//! optionally it feeds the runtime's camera with generated RGB24 frames on a
//! FIFO or file (`--camera-out`). Faults by flag, each `FROM-TO` in seconds
//! since start. At the end it prints a JSON report: drive-command periods
//! (median, worst, jitter), counter and checksum errors, the first braking
//! command after `--watch`, throttle while disengaged, heartbeat loss.
//!
//! With `--world EPISODE` (a name of the `nocrash` suite, e.g.
//! `training-empty-r00-w1`; binaries built with the `world` feature) the
//! vehicle is the world's ego car instead of the point-mass model: the
//! closed loop's live mode. Its speed and the route planner's command go on
//! the bus, the drive commands read move it (`statedrive::world::drive::Live`,
//! the same world and scoring as the lockstep benchmark, on the wall
//! clock), the camera frames written to `--camera-out` are its central
//! camera rendered at `--camera-size`, and the report gains the episode's
//! score (`world`). The run lasts `--duration`: once the episode has ended
//! (goal, collision, time-out) the car stands still where it ended.
//! Faults are injected as without it.

use std::io::Write as _;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use serde_json::json;

use statedrive::control::clock::{MonotonicClock, now_us};
use statedrive::io::bus::{BusEvent, RawBus};
use statedrive::sim::{Fault, FaultKind, Message, VehicleSim};

use crate::interface::VehicleArgs;
use crate::within;

/// `statedrive sim` arguments.
#[derive(clap::Args)]
pub struct SimArgs {
    /// SocketCAN interface.
    #[arg(long)]
    pub can: String,
    /// The vehicle: config, DBC and mapping.
    #[command(flatten)]
    pub vehicle: VehicleArgs,
    /// Initial (and the driver's cruise) speed, m/s (0 to 100).
    #[arg(long, default_value_t = 5.0, value_parser = within(0.0, 100.0))]
    pub speed: f64,
    /// Run for this many seconds (0 to 86400).
    #[arg(long, default_value_t = 10.0, value_parser = within(0.0, 86_400.0))]
    pub duration: f64,
    /// Navigation command changes, T:CODE (seconds, CARLA code 2-5).
    #[arg(long = "nav", value_name = "T:CODE")]
    pub nav: Vec<String>,
    /// Stop sending a message: speed|overrides|nav:FROM-TO.
    #[arg(long = "drop", value_name = "MSG:FROM-TO")]
    pub drop: Vec<String>,
    /// Corrupt a message's checksum: MSG:FROM-TO.
    #[arg(long = "corrupt", value_name = "MSG:FROM-TO")]
    pub corrupt: Vec<String>,
    /// Freeze a message's counter: MSG:FROM-TO.
    #[arg(long = "freeze", value_name = "MSG:FROM-TO")]
    pub freeze: Vec<String>,
    /// Send nothing: FROM-TO.
    #[arg(long = "silence", value_name = "FROM-TO")]
    pub silence: Vec<String>,
    /// Press the brake pedal: FROM-TO.
    #[arg(long = "override", value_name = "FROM-TO")]
    pub driver_override: Vec<String>,
    /// Hold the engage button (the mapping's `rx.engage`): FROM-TO.
    #[arg(long = "press-engage", value_name = "FROM-TO")]
    pub press_engage: Vec<String>,
    /// Hold the cancel button (the mapping's `rx.disengage`): FROM-TO.
    #[arg(long = "press-cancel", value_name = "FROM-TO")]
    pub press_cancel: Vec<String>,
    /// Flood bad-checksum frames: N:FROM-TO (N per ms).
    #[arg(long = "flood", value_name = "N:FROM-TO")]
    pub flood: Vec<String>,
    /// Report the first braking command after this time (s, 0 to 86400).
    #[arg(long, value_parser = within(0.0, 86_400.0))]
    pub watch: Option<f64>,
    /// The runtime's heartbeat is lost after this long without one (ms, 1 to 60000).
    #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(1..=60_000))]
    pub heartbeat_timeout_ms: u64,
    /// Write generated camera frames here (a FIFO or file).
    #[arg(long)]
    pub camera_out: Option<PathBuf>,
    /// Size of the generated frames, WxH.
    #[arg(long, default_value = "320x240")]
    pub camera_size: String,
    /// Rate of the generated frames (0.1 to 1000).
    #[arg(long, default_value_t = 10.0, value_parser = within(0.1, 1000.0))]
    pub fps: f64,
    /// Write the report here too.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Be the world's ego car in this episode of the nocrash suite (e.g.
    /// training-empty-r00-w1) instead of the point-mass vehicle.
    #[cfg(feature = "world")]
    #[arg(long)]
    pub world: Option<String>,
    /// The suite's seed (routes, towns, traffic) for --world.
    #[cfg(feature = "world")]
    #[arg(long, default_value_t = 1, requires = "world")]
    pub world_seed: u64,
}

/// The world's ego car as the simulated vehicle (`--world`).
/// A time in seconds on the command line: 0 to a day.
fn seconds(text: &str, flag: &str, whole: &str) -> Result<u64> {
    let x = within(0.0, 86_400.0)(text).map_err(|e| anyhow::anyhow!("{flag} {whole:?}: {e}"))?;
    Ok((x * 1e6) as u64)
}

fn span(text: &str, flag: &str) -> Result<(u64, u64)> {
    let (a, b) = text
        .split_once('-')
        .with_context(|| format!("{flag} {text:?}: expected FROM-TO in seconds"))?;
    Ok((seconds(a, flag, text)?, seconds(b, flag, text)?))
}

fn message(text: &str, flag: &str) -> Result<(Message, u64, u64)> {
    let (m, rest) = text
        .split_once(':')
        .with_context(|| format!("{flag} {text:?}: expected MSG:FROM-TO"))?;
    let m = match m {
        "speed" => Message::Speed,
        "overrides" => Message::Overrides,
        "nav" => Message::Nav,
        other => bail!("{flag} {text:?}: unknown message {other:?} (speed, overrides, nav)"),
    };
    let (a, b) = span(rest, flag)?;
    Ok((m, a, b))
}

fn frame_image(width: usize, height: usize, distance: f64, buf: &mut [u8]) {
    // A road-grey frame with a bright band that moves with the distance driven.
    let band = ((distance * 20.0) as usize) % height.max(1);
    for y in 0..height {
        let v = if (y + height - band) % height < height / 8 {
            230
        } else {
            90
        };
        for x in 0..width {
            let i = (y * width + x) * 3;
            buf[i] = v;
            buf[i + 1] = v;
            buf[i + 2] = (v as usize * x / width.max(1)) as u8;
        }
    }
}

pub fn run(args: SimArgs) -> Result<()> {
    let (cw, ch) = statedrive::io::frame::parse_size(&args.camera_size).with_context(|| {
        format!(
            "--camera-size {:?}: expected WxH, each side 1 to {} pixels",
            args.camera_size,
            statedrive::io::frame::MAX_SIDE
        )
    })?;
    statedrive::io::frame::frame_bytes(cw, ch)
        .map_err(|e| anyhow::anyhow!("--camera-size {:?}: {e}", args.camera_size))?;
    let (_cfg, db, map) = args.vehicle.load()?;
    let mut sim = VehicleSim::new(db.clone(), map.clone(), args.speed);
    for (flag, list, make) in [
        (
            "--drop",
            &args.drop,
            FaultKind::Drop as fn(Message) -> FaultKind,
        ),
        ("--corrupt", &args.corrupt, FaultKind::CorruptChecksum),
        ("--freeze", &args.freeze, FaultKind::FreezeCounter),
    ] {
        for t in list {
            let (m, from_us, to_us) = message(t, flag)?;
            sim.inject(Fault {
                kind: make(m),
                from_us,
                to_us,
            });
        }
    }
    for (flag, list, kind) in [
        ("--silence", &args.silence, FaultKind::Silence),
        (
            "--override",
            &args.driver_override,
            FaultKind::DriverOverride,
        ),
        ("--press-engage", &args.press_engage, FaultKind::EngagePress),
        ("--press-cancel", &args.press_cancel, FaultKind::CancelPress),
    ] {
        for t in list {
            let (from_us, to_us) = span(t, flag)?;
            sim.inject(Fault {
                kind,
                from_us,
                to_us,
            });
        }
    }
    for t in &args.flood {
        let (n, rest) = t
            .split_once(':')
            .with_context(|| format!("--flood {t:?}: expected N:FROM-TO"))?;
        let per_ms: u32 = n
            .parse()
            .ok()
            .filter(|n| (1..=100).contains(n))
            .with_context(|| format!("--flood {t:?}: {n:?} is not a count of 1 to 100"))?;
        let (from_us, to_us) = span(rest, "--flood")?;
        sim.inject(Fault {
            kind: FaultKind::Flood { per_ms },
            from_us,
            to_us,
        });
    }
    for t in &args.nav {
        let (at, code) = t
            .split_once(':')
            .with_context(|| format!("--nav {t:?}: expected T:CODE"))?;
        let at_us = seconds(at, "--nav", t)?;
        let code: u8 = code
            .parse()
            .ok()
            .filter(|c| (2..=5).contains(c))
            .with_context(|| format!("--nav {t:?}: the code must be 2-5"))?;
        sim.change_nav(at_us, code);
    }
    if let Some(w) = args.watch {
        sim.watch((w * 1e6) as u64);
    }
    let rx_ids: Vec<(u32, bool)> = [map.drive_message(), map.status_message()]
        .iter()
        .map(|&m| (db.messages()[m].id, db.messages()[m].extended))
        .collect();
    let mut rx =
        crate::interface::open_bus(&db, &map, &args.can, &rx_ids, Duration::from_millis(5))?;
    let mut tx = crate::interface::open_bus(&db, &map, &args.can, &[], Duration::from_millis(5))?;

    let mut camera = match &args.camera_out {
        Some(p) => Some(
            std::fs::OpenOptions::new()
                .write(true)
                .create(true)
                .truncate(false)
                .open(p)
                .with_context(|| format!("{}: cannot open for writing", p.display()))?,
        ),
        None => None,
    };
    #[cfg(feature = "world")]
    let world = args
        .world
        .as_deref()
        .map(|id| {
            statedrive::world::benchmark::Staged::load(
                statedrive::world::benchmark::Suite::NoCrash,
                id,
                args.world_seed,
            )
            .map_err(|e| anyhow::anyhow!("--world {e}"))
        })
        .transpose()?;
    #[cfg(feature = "world")]
    let mut live = world.as_ref().map(|w| w.live(cw, ch, args.fps));
    let mut image = vec![0u8; cw * ch * 3];
    let frame_period = (1e6 / args.fps) as u64;
    let mut next_frame = 0u64;
    let mut distance = 0.0;

    let clock = MonotonicClock::new();
    let end = (args.duration * 1e6) as u64;
    let mut heartbeat_lost_at: Option<u64> = None;
    let mut tx_errors = 0u64;
    loop {
        let now = now_us(&clock);
        if now >= end {
            break;
        }
        #[cfg(feature = "world")]
        if let Some(l) = live.as_mut() {
            // Once the episode has ended the car stands where it ended and
            // the bus goes on until --duration (the runtime is not cut off).
            l.advance(now);
            let v = l.signals();
            sim.speed = v.speed;
            sim.nav = v.nav;
        }
        let mut out = Vec::new();
        sim.due_frames(now, &mut |f| out.push(f));
        for f in &out {
            if tx.write(f).is_err() {
                tx_errors += 1;
            }
        }
        while let Ok(Some(ev)) = rx.read(Duration::from_micros(200)) {
            if let BusEvent::Frame(f) = ev {
                sim.on_frame(&f, now_us(&clock));
            }
        }
        #[cfg(feature = "world")]
        if let (Some(l), Some([steer, throttle, brake, engaged])) =
            (live.as_mut(), sim.view.last_drive)
        {
            l.command(statedrive_can::vehicle::DriveCommand {
                steer,
                throttle,
                brake,
                engaged: engaged >= 0.5,
            });
        }
        if let Some(last) = sim.view.last_status_us
            && heartbeat_lost_at.is_none()
            && now.saturating_sub(last) > args.heartbeat_timeout_ms * 1000
        {
            heartbeat_lost_at = Some(now);
        }
        #[cfg(feature = "world")]
        let rendered = live
            .as_mut()
            .map(|l| l.camera(now, &mut |_| {}).map(|f| f.rgb.as_slice()));
        #[cfg(not(feature = "world"))]
        let rendered: Option<Option<&[u8]>> = None;
        let frame: Option<&[u8]> = match rendered {
            // The world's camera: its frame when one is due.
            Some(f) => f,
            None if now >= next_frame => {
                frame_image(cw, ch, distance, &mut image);
                next_frame = now + frame_period;
                Some(&image)
            }
            None => None,
        };
        if let (Some(cam), Some(frame)) = (camera.as_mut(), frame)
            && let Err(e) = cam.write_all(frame)
        {
            // The runtime stopped reading (it exited or was killed): keep
            // simulating the bus, e.g. to see its heartbeat stop.
            log::warn!("--camera-out: the runtime's camera input closed ({e}); no more frames");
            camera = None;
        }
        let dt = 0.001;
        #[cfg(feature = "world")]
        let in_world = live.is_some();
        #[cfg(not(feature = "world"))]
        let in_world = false;
        if !in_world {
            sim.integrate(dt);
        }
        distance += sim.speed * dt;
        std::thread::sleep(Duration::from_micros(800));
    }
    let periods = sim.view.drive_periods();
    #[cfg(feature = "world")]
    let world_score = live
        .as_ref()
        .zip(world.as_ref())
        .map(|(l, w)| json!({"episode": w.id, "ended": l.outcome().is_some(), "score": l.score()}));
    #[cfg(not(feature = "world"))]
    let world_score: Option<serde_json::Value> = None;
    let report = json!({
        "duration_s": args.duration,
        "drive_frames": sim.view.drive_frames,
        "drive_period_ms": {"median": periods.median, "worst": periods.worst, "best": periods.best, "jitter": periods.jitter},
        "bad_checksums": sim.view.bad_checksums,
        "counter_errors": sim.view.counter_errors,
        "status_frames": sim.view.status_frames,
        "guard_state": sim.view.guard_state,
        "throttle_while_disengaged": sim.view.throttle_while_disengaged,
        "throttle_after_brake": sim.view.throttle_after_brake,
        "engaged_before_watch": sim.view.engaged_before_watch,
        "watch_s": args.watch,
        "first_brake_after_s": sim.view.first_brake_after_us.map(|t| t as f64 / 1e6),
        "first_steer_change_after_s": sim.view.first_steer_change_after_us.map(|t| t as f64 / 1e6),
        "heartbeat_lost_at_s": heartbeat_lost_at.map(|t| t as f64 / 1e6),
        "first_engaged_s": sim.view.first_engaged_us.map(|t| t as f64 / 1e6),
        "first_disengaged_after_engaged_s": sim.view.first_disengaged_after_engaged_us.map(|t| t as f64 / 1e6),
        "last_status_s": sim.view.last_status_us.map(|t| t as f64 / 1e6),
        "final_speed": sim.speed,
        "tx_errors": tx_errors,
        "world": world_score,
    });
    println!("{report}");
    if let Some(p) = &args.report {
        std::fs::write(p, format!("{report}\n"))
            .with_context(|| format!("{}: cannot write", p.display()))?;
    }
    Ok(())
}
