//! `statedrive`: the vehicle runtime's command line.
//!
//! Owns argument parsing, file I/O at the edges (bundle folder, PNG frames)
//! and output formatting; the work is in the library. Every failure is one
//! `error: ...` line on stderr naming the file or field, and a non-zero exit.
//!
//! The usage text is clap's (`statedrive --help`, `statedrive SUBCOMMAND
//! --help`); docs/cli.md's command lines are checked against it by
//! tests/usage.rs.

/// The process's allocator: the system's until `statedrive run` reserves
/// the fixed heap (`[memory] heap_mb`).
#[global_allocator]
static HEAP: statedrive::io::heap::FixedHeap = statedrive::io::heap::FixedHeap::new();

mod can;
#[cfg(feature = "world")]
mod closed_loop;
mod interface;
#[cfg(feature = "world")]
mod jobs;
mod logger;
mod probe;
mod replay;
mod run;
#[cfg(feature = "sim")]
mod sim;
mod threads;
#[cfg(feature = "world")]
mod world;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use serde_json::json;

use statedrive::io::camera::RgbImage;
use statedrive::model::bundle::Bundle;
use statedrive::model::contract::Command;
use statedrive::model::fast_ops::FastOps;
use statedrive::model::policy::{Policy, PolicyInput, PolicyOutput, VehicleState};
use statedrive::model::tract_policy::TractPolicy;

#[derive(Parser)]
#[command(name = "statedrive", version, about = "statedrive vehicle runtime")]
struct Cli {
    /// Log lines as JSON (default: human lines) on stderr.
    #[arg(long, global = true)]
    log_json: bool,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Check a bundle (manifest, hashes, graph I/O, tract planning) and summarise it.
    CheckBundle {
        /// The bundle folder.
        dir: PathBuf,
        /// Also print the tract kernels selected on this machine (ISA,
        /// element-wise routines, matrix-multiply kernels per part).
        #[arg(long)]
        kernels: bool,
    },
    /// Run one frame through the commanded branch; JSON on stdout.
    Infer {
        /// The bundle folder.
        #[arg(long)]
        bundle: PathBuf,
        /// An RGB PNG at any camera size.
        #[arg(long)]
        image: PathBuf,
        /// follow_lane, left, right or straight.
        #[arg(long)]
        command: String,
        /// Vehicle speed, m/s.
        #[arg(long, allow_negative_numbers = true)]
        speed: f32,
        /// Steer applied at the previous tick, [-1, 1].
        #[arg(long, allow_negative_numbers = true)]
        steer: f32,
        /// Throttle applied at the previous tick, [0, 1].
        #[arg(long, allow_negative_numbers = true)]
        throttle: f32,
        /// Brake applied at the previous tick, [0, 1].
        #[arg(long, allow_negative_numbers = true)]
        brake: f32,
        /// Also write the attention maps drawn on the image (stage 1 left,
        /// stage 2 right, with the outputs written on them) to this PNG.
        #[arg(long)]
        explain: Option<PathBuf>,
    },
    /// Time preprocessing and each part per frame; JSON samples (µs) on stdout.
    Bench {
        /// The bundle folder.
        #[arg(long, required_unless_present = "peak")]
        bundle: Option<PathBuf>,
        /// Instead, the core's multiply-add peak: its clock from a chain of
        /// dependent FMAs (4 cycles each), the peak that clock and the ISA
        /// give, and what independent chains reach; one JSON line.
        #[arg(long, conflicts_with_all = ["profile", "bundle"])]
        peak: bool,
        /// An RGB PNG (default: a mid-grey 800x600 frame).
        #[arg(long)]
        image: Option<PathBuf>,
        /// The branch to run.
        #[arg(long, default_value = "follow_lane")]
        command: String,
        /// Timed frames (1 to 1000000: the samples are kept in memory).
        #[arg(long, default_value_t = 500, value_parser = clap::value_parser!(u64).range(1..=1_000_000))]
        frames: u64,
        /// Untimed frames first (0 to 100000).
        #[arg(long, default_value_t = 50, value_parser = clap::value_parser!(u64).range(0..=100_000))]
        warmup: u64,
        /// Instead of the samples, print every node of each part's
        /// optimised plan with its op, shape and median time, slowest
        /// first, and the shares of matmul, packing and the rest.
        #[arg(long)]
        profile: bool,
        /// With --profile: only the N slowest nodes of each part.
        #[arg(long, requires = "profile")]
        top: Option<usize>,
        /// The fixed heap to run on, MiB, as `statedrive run` does (its
        /// `[memory] heap_mb` default); 0: the system allocator.
        #[arg(long, default_value_t = statedrive::control::config::Memory::default().heap_mb as u64,
              value_parser = clap::value_parser!(u64).range(0..=65536))]
        heap_mb: u64,
        /// statedrive's own ops in the plan, to measure each against
        /// tract's: `all`, `none` (tract's ops only), or a list of `elu`,
        /// `softmax`, `conv`, `linear`, `attention`.
        #[arg(long, default_value = "all", value_parser = FastOps::parse)]
        ops: FastOps,
        /// Threads for tract's matrix products (1 to 16), as `[policy]
        /// threads` in `statedrive run`; not pinned.
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=16))]
        threads: u64,
    },
    /// Drive a recorded CARLA100 episode through the control loop; CAN out to OUT/can.log.
    Replay(replay::ReplayArgs),
    /// The live loop: camera in, SocketCAN (or the file backend) in and out.
    Run(run::RunArgs),
    /// A vehicle simulator on a CAN bus, for hardware-in-the-loop tests
    /// (built with the `sim` feature).
    #[cfg(feature = "sim")]
    Sim(Box<sim::SimArgs>),
    /// Camera sources: take frames from one and report them.
    #[command(subcommand)]
    Camera(probe::CameraCmd),
    /// CAN codec: decode, encode, read candump logs with a DBC.
    #[command(subcommand)]
    Can(can::CanCmd),
    /// The driving world: collect datasets, show frames and maps (built
    /// with the `world` feature).
    #[cfg(feature = "world")]
    #[command(subcommand)]
    World(world::WorldCmd),
}

/// When `main` began: `statedrive run` reports its start-up from here
/// (the loader's and Rust's runtime set-up before it are not counted).
static STARTED: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();

fn main() -> ExitCode {
    STARTED.get_or_init(Instant::now);
    let cli = Cli::parse();
    logger::init(cli.log_json);
    // The report commands end quietly when their reader goes away; the
    // live loop and the simulator handle a closed output themselves.
    let live = matches!(cli.cmd, Cmd::Run(_));
    #[cfg(feature = "sim")]
    let live = live || matches!(cli.cmd, Cmd::Sim(_));
    if !live && let Err(why) = statedrive::io::rt::default_sigpipe().result {
        log::warn!("SIGPIPE: {why}");
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", one_line(&e));
            ExitCode::FAILURE
        }
    }
}

/// An error and its causes on one line, each message once: an error whose
/// message already includes its source's (most of ours name the file and
/// then say why) is not followed by the source again.
fn one_line(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string().replace('\n', " ");
        if line.contains(text.as_str()) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

fn run(cli: Cli) -> Result<()> {
    match cli.cmd {
        Cmd::CheckBundle { dir, kernels } => check_bundle(&dir, kernels),
        Cmd::Infer {
            bundle,
            image,
            command,
            speed,
            steer,
            throttle,
            brake,
            explain,
        } => {
            let state = VehicleState {
                speed,
                steer,
                throttle,
                brake,
            };
            infer(&bundle, &image, &command, state, explain.as_deref())
        }
        Cmd::Bench {
            bundle,
            peak,
            image,
            command,
            frames,
            warmup,
            profile,
            top,
            heap_mb,
            ops,
            threads,
        } => {
            if peak {
                return bench_peak();
            }
            let Some(bundle) = bundle else {
                bail!("bench: --bundle DIR is required");
            };
            reserve_heap(heap_mb as usize)?;
            threads::configure(threads as usize, None)?;
            let frames = frames as usize;
            let warmup = warmup as usize;
            let setup = BenchSetup {
                dir: &bundle,
                image: image.as_deref(),
                command: &command,
                ops,
                threads,
            };
            if profile {
                bench_profile(&setup, frames, warmup, top)
            } else {
                bench(&setup, frames, warmup)
            }
        }
        Cmd::Camera(cmd) => probe::run(cmd),
        Cmd::Can(cmd) => can::run(cmd),
        Cmd::Replay(args) => replay::run(args),
        Cmd::Run(args) => run::run(args),
        #[cfg(feature = "sim")]
        Cmd::Sim(args) => sim::run(*args),
        #[cfg(feature = "world")]
        Cmd::World(cmd) => world::run(cmd),
    }
}

/// A clap parser for a number in `[lo, hi]` (the range is in the error).
#[cfg(any(feature = "sim", feature = "world"))]
pub(crate) fn within(lo: f64, hi: f64) -> impl Fn(&str) -> Result<f64, String> + Clone {
    move |text| {
        let v: f64 = text
            .parse()
            .map_err(|_| format!("{text:?} is not a number"))?;
        if (lo..=hi).contains(&v) {
            Ok(v)
        } else {
            Err(format!("{v:?} is outside [{lo}, {hi}]"))
        }
    }
}

fn parse_command(name: &str) -> Result<Command> {
    Command::from_name(name).with_context(|| {
        let known: Vec<&str> = Command::ALL.iter().map(|c| c.name()).collect();
        format!("--command: unknown command {name:?}; known: {known:?}")
    })
}

fn check_state(s: VehicleState) -> Result<()> {
    let fields = [
        ("--speed", s.speed, 0.0, 100.0),
        ("--steer", s.steer, -1.0, 1.0),
        ("--throttle", s.throttle, 0.0, 1.0),
        ("--brake", s.brake, 0.0, 1.0),
    ];
    for (name, v, lo, hi) in fields {
        if !(v.is_finite() && (lo..=hi).contains(&v)) {
            bail!("{name}: {v} is outside [{lo}, {hi}]");
        }
    }
    Ok(())
}

fn check_bundle(dir: &Path, kernels: bool) -> Result<()> {
    let t0 = Instant::now();
    let bundle = Bundle::open(dir)?;
    let t1 = Instant::now();
    let plans = bundle.plan()?;
    let t2 = Instant::now();
    let m = bundle.manifest();
    println!(
        "bundle {}: format {}, opset {}, {} parts, hashes ok, graph I/O ok, planned with tract",
        dir.display(),
        m.format_version,
        m.opset,
        m.files.len()
    );
    if m.model.has_stop_stage() {
        println!("  stages 2: stop/go, then command");
    } else {
        println!(
            "  stages 1: the single-stage ablation (no stop intentions; stage1 is the token embedding)"
        );
    }
    println!(
        "  {:<24} {:<9} {:>10} {:>10}  {:<16}  io",
        "part", "role", "params", "stored", "sha256"
    );
    let shapes = |specs: &[statedrive::model::contract::TensorSpec]| {
        specs
            .iter()
            .map(|s| format!("{}{:?}", s.name, s.shape))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut total = 0;
    for p in bundle.parts() {
        total += p.parameters;
        println!(
            "  {:<24} {:<9} {:>10} {:>10}  {:<16}  {} -> {}",
            p.path,
            p.role.name(),
            p.parameters,
            p.stored_weights,
            &p.sha256[..16],
            shapes(p.inputs),
            shapes(p.outputs)
        );
    }
    println!("  total parameters {total}");
    println!("  provenance {}", m.provenance);
    println!(
        "  checked in {:.0} ms, planned in {:.0} ms",
        (t1 - t0).as_secs_f64() * 1e3,
        (t2 - t1).as_secs_f64() * 1e3
    );
    if kernels {
        let k = plans.kernels();
        println!("tract kernels on this machine: ISA {}", k.isa);
        let routines: Vec<String> = k.routines.iter().map(|(f, n)| format!("{f}={n}")).collect();
        println!("  routines (f32): {}", routines.join(" "));
        // Parts with the same kernels (the branches' stages) on one line.
        let groups = k.matmul_groups();
        for (parts, list) in groups {
            println!("  matmul {}: {list}", parts.join(", "));
        }
    }
    Ok(())
}

fn infer(
    dir: &Path,
    image: &Path,
    command: &str,
    state: VehicleState,
    explain: Option<&Path>,
) -> Result<()> {
    let command = parse_command(command)?;
    check_state(state)?;
    if let Some(p) = explain {
        check_png_name(p, "--explain")?;
    }
    let img = RgbImage::load(image)?;
    let (bundle, mut policy) = TractPolicy::load(dir, img.width, img.height)?;
    if !policy.has_branch(command) {
        bail!("{}: the bundle has no branch for {command}", dir.display());
    }
    let mut out = PolicyOutput::default();
    let input = PolicyInput {
        frame: img.frame(),
        state,
        command,
    };
    policy.step(&input, &mut out)?;
    // A NaN from the model is the model's, not a bad flag: say which output.
    let outputs = [
        ("stop[traffic_light]", out.stop[0]),
        ("stop[pedestrian]", out.stop[1]),
        ("stop[vehicle]", out.stop[2]),
        ("steer", out.steer),
        ("throttle", out.throttle),
        ("brake", out.brake),
    ];
    // The attention maps too: tract's Tanh and Sigmoid turn a NaN into a
    // finite value (-1, 0), so NaN weights can give finite controls; the
    // attention's softmax keeps the NaN.
    let maps = [
        ("attention1", out.attention1.iter().find(|v| !v.is_finite())),
        ("attention2", out.attention2.iter().find(|v| !v.is_finite())),
    ];
    let maps = maps.iter().filter_map(|(n, v)| v.map(|v| (*n, *v)));
    if let Some((name, v)) = outputs
        .iter()
        .copied()
        .chain(maps)
        .find(|(_, v)| !v.is_finite())
    {
        bail!(
            "{}: the model's output {name} is {v} for this frame (branch {}); the bundle's weights are broken",
            dir.display(),
            command.name()
        );
    }
    let t = Instant::now();
    let next_speed = policy.next_speed(out.steer, out.throttle, out.brake, state.speed)?;
    let ccm_us = t.elapsed().as_secs_f64() * 1e6;
    let us = |d: std::time::Duration| d.as_secs_f64() * 1e6;
    let two_stage = bundle.manifest().model.has_stop_stage();
    let report = json!({
        "bundle": bundle.root(),
        "image": image,
        "command": command.name(),
        "code": command.code(),
        "state": state.to_array(),
        "stages": bundle.manifest().model.stages,
        // A single-stage model has no stop intentions and one map.
        "stop": two_stage.then_some(out.stop),
        "steer": out.steer,
        "throttle": out.throttle,
        "brake": out.brake,
        "attention1": two_stage.then(|| out.attention1.to_vec()),
        "attention2": out.attention2.to_vec(),
        "ccm_next_speed": next_speed,
        "timings_us": {
            "preprocess": us(out.timings.preprocess),
            "backbone": us(out.timings.backbone),
            "stage1": us(out.timings.stage1),
            "stage2": us(out.timings.stage2),
            "ccm": ccm_us,
            "total": us(out.timings.total()),
        },
    });
    if let Some(p) = explain {
        let (w, h) = (img.width, img.height);
        let view = statedrive::explain::View {
            crop: policy.crop_box(),
            grid: policy.token_grid(),
        };
        let pic = statedrive::explain::draw_both(&img.rgb, (w, h), &view, &out, command, two_stage);
        image::RgbImage::from_raw(2 * w as u32, h as u32, pic)
            .context("the explanation's picture")?
            .save(p)
            .with_context(|| format!("--explain {}: cannot write", p.display()))?;
    }
    println!("{report}");
    Ok(())
}

/// Refuse an output picture not named `NAME.png` before any work.
fn check_png_name(p: &Path, flag: &str) -> Result<()> {
    if p.extension().and_then(|e| e.to_str()) != Some("png") {
        bail!(
            "{flag} {}: the picture is a PNG: name it NAME.png",
            p.display()
        );
    }
    Ok(())
}

/// Run on the fixed heap of `mib` MiB, as `statedrive run` does (0: the
/// system allocator), so that the bench measures what the vehicle runs.
fn reserve_heap(mib: usize) -> Result<()> {
    if mib > 0 {
        HEAP.reserve(mib)?;
        log::info!(
            "memory: fixed heap of {mib} MiB reserved and pre-faulted (TLSF), as statedrive run"
        );
    } else {
        log::info!("memory: system allocator (--heap-mb 0)");
    }
    Ok(())
}

/// What a bench runs: the bundle, the frame (`image` or a mid-grey
/// 800 × 600 one), the branch and statedrive's ops.
struct BenchSetup<'a> {
    dir: &'a Path,
    image: Option<&'a Path>,
    command: &'a str,
    ops: FastOps,
    threads: u64,
}

impl BenchSetup<'_> {
    fn load(&self) -> Result<(RgbImage, TractPolicy, Command)> {
        let command = parse_command(self.command)?;
        let img = match self.image {
            Some(p) => RgbImage::load(p)?,
            None => RgbImage {
                width: 800,
                height: 600,
                rgb: vec![128; 800 * 600 * 3],
            },
        };
        let (_bundle, policy) = TractPolicy::load_with(self.dir, img.width, img.height, self.ops)?;
        Ok((img, policy, command))
    }
}

/// The bench's policy input: `img` at a steady 5 m/s with some throttle.
fn bench_input(img: &RgbImage, command: Command) -> PolicyInput<'_> {
    PolicyInput {
        frame: img.frame(),
        state: VehicleState {
            speed: 5.0,
            steer: 0.0,
            throttle: 0.3,
            brake: 0.0,
        },
        command,
    }
}

/// `bench --peak`: the clock from the latency of dependent FMAs (4 cycles
/// each on the cores this targets), the peak it gives with the ISA's FMA
/// width and two FMA pipes, and the throughput independent chains reach;
/// medians of 15 runs each.
fn bench_peak() -> Result<()> {
    use statedrive::model::kernels::{self, Isa};
    let isa = Isa::detect();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    const CHAIN: usize = 20_000_000;
    const ROUNDS: usize = 2_000_000;
    let mut sink = 0.0f32;
    let mut clock = vec![];
    let mut achieved = vec![];
    for _ in 0..15 {
        let t = std::time::Instant::now();
        sink += kernels::fma_chain(isa, CHAIN);
        clock.push(4.0 * CHAIN as f64 / t.elapsed().as_secs_f64() / 1e9);
        let t = std::time::Instant::now();
        let (s, flops) = kernels::fma_rounds(isa, ROUNDS);
        sink += s;
        achieved.push(flops as f64 / t.elapsed().as_secs_f64() / 1e9);
    }
    let ghz = median(clock);
    // FLOPs a cycle: lanes × 2 (multiply and add) × 2 FMA pipes.
    let lanes = match isa {
        Isa::Avx2Fma => 8.0,
        Isa::Neon => 4.0,
        Isa::Scalar => 1.0,
    };
    let per_cycle = lanes * 2.0 * 2.0;
    println!(
        "{}",
        serde_json::json!({
            "isa": isa.name(),
            "clock_ghz": (ghz * 100.0).round() / 100.0,
            "flops_per_cycle": per_cycle,
            "peak_gflops": (ghz * per_cycle * 10.0).round() / 10.0,
            "achieved_gflops": (median(achieved) * 10.0).round() / 10.0,
            "check": sink.is_finite(),
        })
    );
    Ok(())
}

/// `bench --profile`: every node of each part that ran, its median time
/// over `frames` frames (after `warmup`), slowest first, and the shares.
fn bench_profile(
    setup: &BenchSetup,
    frames: usize,
    warmup: usize,
    top: Option<usize>,
) -> Result<()> {
    let (img, mut policy, command) = setup.load()?;
    let input = bench_input(&img, command);
    let mut out = PolicyOutput::default();
    for _ in 0..warmup {
        policy.step(&input, &mut out)?;
    }
    policy.enable_profiling();
    for _ in 0..frames {
        policy.step(&input, &mut out)?;
    }
    println!(
        "profile: {} branch, statedrive ops: {}, {frames} frames after {warmup} warm-up, \
         median per node (µs); node times exclude tract's scheduling between nodes",
        command.name(),
        setup.ops.name()
    );
    for part in policy.profiles() {
        let nodes = part.medians();
        let total: f64 = nodes.iter().map(|(_, t)| t).sum();
        let by_kind = part.by_kind();
        let shares: Vec<String> = by_kind
            .iter()
            .map(|(k, t)| {
                format!(
                    "{} {:.0} µs ({:.0} %)",
                    k.name(),
                    t,
                    100.0 * t / total.max(1e-9)
                )
            })
            .collect();
        println!();
        println!(
            "== {}: {} nodes, {:.0} µs summed over nodes; {}",
            part.path,
            nodes.len(),
            total,
            shares.join(", ")
        );
        println!(
            "{:>9} {:>6}  {:<22} {:<28} node",
            "µs", "share", "op", "output"
        );
        for (n, t) in nodes.iter().take(top.unwrap_or(usize::MAX)) {
            println!(
                "{:>9.1} {:>5.1}%  {:<22} {:<28} {}",
                t,
                100.0 * t / total.max(1e-9),
                n.op,
                n.shape,
                n.name
            );
        }
    }
    Ok(())
}

fn bench(setup: &BenchSetup, frames: usize, warmup: usize) -> Result<()> {
    let (img, mut policy, command) = setup.load()?;
    let input = bench_input(&img, command);
    let mut out = PolicyOutput::default();
    let names = [
        "preprocess",
        "backbone",
        "stage1",
        "stage2",
        "pipeline",
        "step",
    ];
    let mut samples: Vec<Vec<f64>> = vec![Vec::with_capacity(frames); names.len()];
    for i in 0..warmup + frames {
        policy.step(&input, &mut out)?;
        if i >= warmup {
            let t = out.timings;
            let us = |d: std::time::Duration| d.as_secs_f64() * 1e6;
            let parts = [t.preprocess, t.backbone, t.stage1, t.stage2];
            for (s, d) in samples.iter_mut().zip(parts) {
                s.push(us(d));
            }
            samples[4].push(us(t.backbone + t.stage1 + t.stage2));
            samples[5].push(us(t.total()));
        }
    }
    let map: serde_json::Map<String, serde_json::Value> = names
        .iter()
        .zip(samples)
        .map(|(n, s)| (n.to_string(), json!(s)))
        .collect();
    println!(
        "{}",
        json!({"engine": "tract", "unit": "us", "command": command.name(),
               "ops": setup.ops.name(), "threads": setup.threads, "samples": map})
    );
    Ok(())
}
