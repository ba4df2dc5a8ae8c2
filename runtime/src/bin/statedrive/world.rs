//! `statedrive world`: the driving world's tools (feature `world`; not in
//! the vehicle binary).
//!
//! `world collect` drives the expert through episodes and writes them in
//! CARLA100's layout (`statedrive::world::collect`), spread over `--jobs`
//! threads on this machine and, with `--shard I/N`, over machines (shard I
//! writes the episodes whose number is I modulo N, so N shards write the
//! same set one process would); a collision drops the episode and the
//! next attempt is drawn, as CARLA's data collector does. Progress goes to
//! stderr, one line per episode; the summary is one JSON object on stdout.
//! `world show` writes one PNG a person looks at: the central camera and
//! its segmentation after the expert has driven `--seconds` of a route,
//! above a top-down map of the town with the route, the agents and the
//! car's path.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result, bail};
use serde_json::json;

use statedrive::world::collect::{
    Actuation, CollectError, Collector, NOISE_SHARE, Options, Outcome,
};
use statedrive::world::town::TownId;
use statedrive::world::traffic::Density;
use statedrive::world::weather::Weather;

use crate::jobs::{Bar, shard};
use crate::within;

/// The most attempts at one episode before collection stops.
const ATTEMPTS: u32 = 5;

/// `statedrive world` subcommands.
#[derive(clap::Subcommand)]
pub enum WorldCmd {
    /// Drive the expert through episodes and write them (CARLA100's layout).
    Collect(CollectArgs),
    /// Write one PNG: a camera frame, its segmentation, and the town's map.
    Show(ShowArgs),
    /// Drive the expert on many routes in every town and density and
    /// count what happened (collisions, red lights, goals): a table.
    Survey(SurveyArgs),
    /// Drive a NoCrash-form suite in closed loop (the runtime, lockstep)
    /// with a bundle or an oracle; per-episode files and the tables.
    Benchmark(crate::closed_loop::BenchmarkArgs),
    /// The tables of every agent under a benchmark's output folder.
    Report(crate::closed_loop::ReportArgs),
    /// Write one PNG of every weather in both towns: the central camera
    /// and its segmentation, 320 × 240 each, a row per weather.
    Gallery(GalleryArgs),
}

/// `statedrive world gallery` arguments.
#[derive(clap::Args)]
pub struct GalleryArgs {
    /// Seconds the expert drives (in regular traffic) before the frames are taken (0 to 600).
    #[arg(long, default_value_t = 15.0, value_parser = within(0.0, 600.0))]
    pub seconds: f64,
    /// The seed every draw comes from.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The PNG to write.
    #[arg(long)]
    pub out: PathBuf,
}

/// `statedrive world survey` arguments.
#[derive(clap::Args)]
pub struct SurveyArgs {
    /// Routes per town and density (1 to 10000).
    #[arg(long, default_value_t = 25, value_parser = clap::value_parser!(u64).range(1..=10_000))]
    pub routes: u64,
    /// The seed every draw comes from.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Print JSON lines instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// What every world command takes.
#[derive(clap::Args)]
pub struct Scene {
    /// Town01 (training) or Town02 (new).
    #[arg(long, default_value = "Town01", value_parser = town)]
    pub town: TownId,
    /// A weather by CARLA id or name: 1 ClearNoon, 3 WetNoon, 6 HardRainNoon,
    /// 8 ClearSunset (training), 10 WetSunset, 14 SoftRainSunset (new).
    #[arg(long, default_value = "ClearNoon", value_parser = weather)]
    pub weather: Weather,
    /// empty, regular or dense (NoCrash's counts).
    #[arg(long, default_value = "regular", value_parser = density)]
    pub density: Density,
    /// The seed every draw comes from.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

/// `statedrive world collect` arguments.
#[derive(clap::Args)]
pub struct CollectArgs {
    #[command(flatten)]
    pub scene: Scene,
    /// Episodes (1 to 100000).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub episodes: u64,
    /// The most frames per episode, at 10 Hz (1 to 100000).
    #[arg(long, default_value_t = 3000, value_parser = clap::value_parser!(u64).range(1..=100_000))]
    pub frames: u64,
    /// The dataset format (CoRL2017's HDF5 is written by `statedrive-export`).
    #[arg(long, default_value = "carla100", value_parser = ["carla100"])]
    pub format: String,
    /// Write the compact form: frames preprocessed to 200 × 88.
    #[arg(long)]
    pub compact: bool,
    /// Inject the data collector's noise on its share of episodes.
    #[arg(long)]
    pub noise: bool,
    /// The share of episodes with lateral noise, and apart from it with
    /// longitudinal noise (0 to 1; CARLA100's collector: 20 in 102).
    #[arg(long, requires = "noise", value_name = "P", value_parser = share)]
    pub noise_share: Option<f64>,
    /// Also the ±30° lateral cameras.
    #[arg(long)]
    pub lateral: bool,
    /// How the expert's (noisy) controls reach the car: `direct` (as they
    /// are, CARLA100's collector) or `runtime` (shaped as the runtime's
    /// guard shapes a policy's: pedal rule, limits, rate limits).
    #[arg(long, default_value = "direct", value_parser = actuation)]
    pub actuation: Actuation,
    /// Threads on this machine (1 to 256).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=256))]
    pub jobs: u64,
    /// Write only the episodes of shard I of N: I/N.
    #[arg(long, value_name = "I/N", value_parser = shard)]
    pub shard: Option<(u64, u64)>,
    /// The dataset folder (episode_NNNNN/ are written in it).
    #[arg(long)]
    pub out: PathBuf,
}

/// `statedrive world show` arguments.
#[derive(clap::Args)]
pub struct ShowArgs {
    #[command(flatten)]
    pub scene: Scene,
    /// Seconds the expert drives before the frame is taken (0 to 600).
    #[arg(long, default_value_t = 20.0, value_parser = within(0.0, 600.0))]
    pub seconds: f64,
    /// The PNG to write.
    #[arg(long)]
    pub out: PathBuf,
}

fn town(s: &str) -> Result<TownId, String> {
    TownId::parse(s).ok_or_else(|| format!("{s:?} is not a town (Town01, Town02)"))
}

fn weather(s: &str) -> Result<Weather, String> {
    Weather::parse(s).ok_or_else(|| {
        let known: Vec<String> = Weather::ALL
            .iter()
            .map(|w| format!("{} {}", w.id, w.name))
            .collect();
        format!("{s:?} is not a weather ({})", known.join(", "))
    })
}

fn density(s: &str) -> Result<Density, String> {
    Density::parse(s).ok_or_else(|| format!("{s:?} is not a density (empty, regular, dense)"))
}

fn actuation(s: &str) -> Result<Actuation, String> {
    Actuation::parse(s).ok_or_else(|| format!("`{s}` is not an actuation (direct, runtime)"))
}

fn share(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("{s:?} is not a share from 0 to 1")),
    }
}

/// Run a `statedrive world` command.
pub fn run(cmd: WorldCmd) -> Result<()> {
    match cmd {
        WorldCmd::Collect(args) => collect(args),
        WorldCmd::Show(args) => show(args),
        WorldCmd::Survey(args) => survey(args),
        WorldCmd::Gallery(args) => gallery(args),
        WorldCmd::Benchmark(args) => crate::closed_loop::benchmark(args),
        WorldCmd::Report(args) => crate::closed_loop::report_cmd(args),
    }
}

fn collect(args: CollectArgs) -> Result<()> {
    let (shard_i, shard_n) = args.shard.unwrap_or((0, 1));
    let mine: Vec<usize> = (0..args.episodes)
        .filter(|k| k % shard_n == shard_i)
        .map(|k| k as usize)
        .collect();
    let options = Options {
        town: args.scene.town,
        weather: args.scene.weather,
        density: args.scene.density,
        seed: args.scene.seed,
        frames: args.frames as usize,
        noise: args
            .noise
            .then_some(args.noise_share.unwrap_or(NOISE_SHARE)),
        lateral: args.lateral,
        compact: args.compact,
        actuation: args.actuation,
    };
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("{}: cannot create", args.out.display()))?;
    let next = AtomicUsize::new(0);
    let frames = AtomicUsize::new(0);
    let finished = AtomicUsize::new(0);
    let bar = Bar::new();
    let done = Mutex::new(Vec::new());
    let total = mine.len();
    crate::jobs::on_threads(args.jobs, total, |stopped| {
        let mut c = Collector::new(options).map_err(anyhow::Error::from)?;
        loop {
            if stopped() {
                return Ok(());
            }
            let k = next.fetch_add(1, Ordering::SeqCst);
            let Some(&index) = mine.get(k) else {
                return Ok(());
            };
            let mut attempt = 0;
            let summary = loop {
                let mut tick = |_| {
                    let n = frames.fetch_add(1, Ordering::Relaxed) + 1;
                    bar.show(finished.load(Ordering::Relaxed), total, n);
                };
                match c.episode(&args.out, index, attempt, &mut tick) {
                    Ok(s) => break s,
                    Err(CollectError::Collision { .. }) if attempt + 1 < ATTEMPTS => {
                        attempt += 1;
                    }
                    Err(e) => return Err(e.into()),
                }
            };
            bar.clear();
            eprintln!(
                "world collect: episode {index:05} ({}/{total}): {} frames, {}, {:.0} m{}",
                k + 1,
                summary.frames,
                summary.outcome.name(),
                summary.route,
                if attempt > 0 {
                    format!(", attempt {attempt}")
                } else {
                    String::new()
                }
            );
            finished.fetch_add(1, Ordering::Relaxed);
            if let Ok(mut d) = done.lock() {
                d.push((index, summary, attempt));
            }
        }
    })
    .inspect_err(|_| bar.clear())?;
    bar.clear();
    let mut done = done
        .into_inner()
        .map_err(|_| anyhow::anyhow!("a collection thread panicked"))?;
    done.sort_by_key(|d| d.0);
    let count = |o: Outcome| done.iter().filter(|d| d.1.outcome == o).count();
    println!(
        "{}",
        json!({
            "episodes": done.len(),
            "frames": done.iter().map(|d| d.1.frames).sum::<usize>(),
            "goal": count(Outcome::Goal),
            "timeout": count(Outcome::Timeout),
            "frames_limit": count(Outcome::Frames),
            "red_lights": done.iter().map(|d| d.1.red_lights).sum::<u32>(),
            "redrawn_after_collision": done.iter().map(|d| d.2).sum::<u32>(),
            "lateral_noise": done.iter().filter(|d| d.1.noise.0).count(),
            "longitudinal_noise": done.iter().filter(|d| d.1.noise.1).count(),
            "out": args.out.display().to_string(),
        })
    );
    Ok(())
}

fn survey(args: SurveyArgs) -> Result<()> {
    use statedrive::world::survey::survey;
    if !args.json {
        println!(
            "| town | density | routes | goals | timeouts | collisions (vehicle / pedestrian / other) | red lights | routes off the road | km | hours |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|");
    }
    let mut failed = Vec::new();
    for town in TownId::ALL {
        for density in Density::ALL {
            let s = survey(town, density, args.routes as usize, args.seed)?;
            if args.json {
                let failures: Vec<_> = s
                    .failures
                    .iter()
                    .map(|f| json!({"route": f.route, "what": f.what, "x": f.at[0], "y": f.at[1], "time": f.time}))
                    .collect();
                println!(
                    "{}",
                    json!({
                        "town": town.name(), "density": density.name(), "routes": s.routes, "goals": s.goals,
                        "timeouts": s.timeouts, "vehicle_collisions": s.vehicle_collisions,
                        "pedestrian_collisions": s.pedestrian_collisions, "other_collisions": s.other_collisions,
                        "red_lights": s.red_lights, "offroad_routes": s.offroad_routes,
                        "offroad_max": s.offroad_max, "km": s.km, "hours": s.hours, "failures": failures,
                    })
                );
            } else {
                println!(
                    "| {} | {} | {} | {} | {} | {} / {} / {} | {} | {} | {:.1} | {:.2} |",
                    town.name(),
                    density.name(),
                    s.routes,
                    s.goals,
                    s.timeouts,
                    s.vehicle_collisions,
                    s.pedestrian_collisions,
                    s.other_collisions,
                    s.red_lights,
                    s.offroad_routes,
                    s.km,
                    s.hours
                );
                failed.extend(s.failures.iter().map(|f| (town, density, *f)));
            }
        }
    }
    if !failed.is_empty() {
        println!("\nRoutes that did not reach their goal cleanly:");
        for (town, density, f) in failed {
            println!(
                "- {} {} route {}: {} at ({:.1}, {:.1}) m, {:.1} s",
                town.name(),
                density.name(),
                f.route,
                f.what,
                f.at[0],
                f.at[1],
                f.time
            );
        }
    }
    Ok(())
}

fn gallery(args: GalleryArgs) -> Result<()> {
    let sheet = statedrive::world::pictures::gallery(args.seed, args.seconds)?;
    write_sheet(&args.out, &sheet)?;
    eprintln!(
        "world gallery: {} ({} x {}): rows {}, columns Town01 RGB, segmentation, Town02 RGB, segmentation",
        args.out.display(),
        sheet.width(),
        sheet.height(),
        Weather::ALL
            .iter()
            .map(|w| w.name)
            .collect::<Vec<_>>()
            .join(", ")
    );
    Ok(())
}

fn show(args: ShowArgs) -> Result<()> {
    let s = &args.scene;
    let (sheet, collided) =
        statedrive::world::pictures::scene(s.town, &s.weather, s.density, s.seed, args.seconds)?;
    write_sheet(&args.out, &sheet)?;
    eprintln!(
        "world show: {} ({} x {}): {} in {}, {} after {} s, {}",
        args.out.display(),
        sheet.width(),
        sheet.height(),
        s.town.name(),
        s.weather.name,
        s.density.name(),
        args.seconds,
        if collided { "collided" } else { "no collision" }
    );
    Ok(())
}

fn write_sheet(out: &Path, sheet: &image::RgbImage) -> Result<()> {
    if out.extension().and_then(|e| e.to_str()) != Some("png") {
        bail!(
            "--out {}: the sheet is a PNG: name it NAME.png",
            out.display()
        );
    }
    sheet
        .save(out)
        .with_context(|| format!("{}: cannot write", out.display()))
}
