//! `statedrive world benchmark` and `statedrive world report`: the runtime
//! driving the world in closed loop (lockstep, `statedrive::world::drive`),
//! episode after episode of a NoCrash-form suite
//! (`statedrive::world::benchmark`), and the tables.
//!
//! The agent is a bundle (`--bundle`, driven by the tract backend, as on the
//! vehicle) or an oracle (`--oracle expert|still|kerb|red-runner`: the
//! sanity rows and the scoring checks). Each episode is written all or
//! nothing into `OUT/AGENT/EPISODE/`: `score.json` (the suite, the agent,
//! the episode's condition, task, town, weather, route and seed, its
//! [`Score`], and the wall time), `trace.jsonl` (one line per tick: speed,
//! position, command, raw and guarded controls, stop intentions, guard
//! mode, faults and interventions), `can.log` (every frame on the bus,
//! both ways, candump format, on the episode's clock from a fixed epoch)
//! and `sheet.png` (12 camera frames, 200 × 150, evenly over the episode,
//! row by row); for a bundle `explain.png` (both stages' attention maps
//! on 8 frames: `statedrive::world::writer`); with `--record-data`, also `carla100/`: the drive as a
//! compact CARLA100 episode, every camera frame with the shadow expert's
//! labels (`statedrive::world::collect::Recorder`), DAgger's data, which
//! `statedrive-export train --data OUT/AGENT/*/carla100` reads. An episode already there and complete
//! (`statedrive::world::results::read_episode`) is not driven again, so a
//! stopped run resumes and shards (`--shard I/N`: the episodes whose
//! number is I modulo N) merge by their files; one driven with another key
//! (agent, bundle hash or oracle, suite, seed, time limit, recording: `RunKey`) is
//! refused, never counted as this run's; an incomplete one is driven again. `--jobs` threads each load
//! the bundle once. Progress goes to stderr (a bar on a terminal, a line
//! per episode); the tables of every agent under `OUT` go to stdout and
//! `OUT/report.md`. File I/O on every tick: a tool, not the vehicle's loop.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Context, Result, bail};

use statedrive::files::OutputDir;
use statedrive::model::policy::Policy;
use statedrive::model::tract_policy::TractPolicy;
use statedrive::world::benchmark::{EpisodeSpec, Scored, Suite, report};
use statedrive::world::drive::{Interface, Oracle, OracleKind, Scenario, Score, Sink, drive};
use statedrive::world::episode::Episode;
use statedrive::world::render::{Solid, buildings};
use statedrive::world::results::{RECORDED, RunKey, check_name, read_episode, visible_dirs};
use statedrive::world::town::{Town, TownId};
use statedrive::world::writer::{EpisodeWriter, recorded_meta, score_document};

use crate::interface::VehicleArgs;
use crate::jobs::Bar;

/// `statedrive world benchmark` arguments.
#[derive(clap::Args)]
#[command(group(clap::ArgGroup::new("agent").required(true).args(["bundle", "oracle"])))]
pub struct BenchmarkArgs {
    /// The bundle to drive.
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// Or an oracle: expert, still, kerb, red-runner.
    #[arg(long, value_parser = oracle)]
    pub oracle: Option<OracleKind>,
    /// The agent's name in the tables and under OUT (default: the bundle
    /// folder's name, or the oracle's).
    #[arg(long)]
    pub name: Option<String>,
    /// The suite: nocrash-small or nocrash.
    #[arg(long, default_value = "nocrash-small", value_parser = suite)]
    pub suite: Suite,
    /// The seed of the suite's routes, towns and traffic.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Only the episodes whose name contains one of these (repeatable).
    #[arg(long)]
    pub only: Vec<String>,
    /// This machine's share: I/N drives the episodes whose number is I modulo N.
    #[arg(long, value_parser = crate::jobs::shard)]
    pub shard: Option<(u64, u64)>,
    /// End each episode by this many simulated seconds (1 to 3600) if its
    /// NoCrash time-out is later: for quick checks; the tables then are not
    /// NoCrash's.
    #[arg(long, value_parser = crate::within(1.0, 3600.0))]
    pub time_limit: Option<f64>,
    /// Also write each drive as a compact CARLA100 episode
    /// (`EPISODE/carla100/`: the camera frames the policy saw, each with
    /// the expert's labels in that state): data from the policy's own
    /// states (DAgger).
    #[arg(long)]
    pub record_data: bool,
    /// Threads (1 to 64), each with its own policy.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub jobs: u64,
    /// Output folder (shared by agents and shards).
    #[arg(long)]
    pub out: PathBuf,
    /// The vehicle: config, DBC and mapping.
    #[command(flatten)]
    pub vehicle: VehicleArgs,
}

/// `statedrive world report` arguments.
#[derive(clap::Args)]
pub struct ReportArgs {
    /// A benchmark's output folder.
    #[arg(long)]
    pub out: PathBuf,
}

fn oracle(s: &str) -> Result<OracleKind, String> {
    OracleKind::parse(s).ok_or_else(|| {
        let names: Vec<&str> = OracleKind::ALL.iter().map(|k| k.name()).collect();
        format!("`{s}` is not an oracle ({})", names.join(", "))
    })
}

fn suite(s: &str) -> Result<Suite, String> {
    Suite::parse(s).ok_or_else(|| format!("`{s}` is not a suite (nocrash-small, nocrash)"))
}

/// The files an episode folder holds.
const OUTPUTS: [&str; 6] = [
    "score.json",
    "trace.jsonl",
    "can.log",
    "sheet.png",
    "explain.png",
    RECORDED,
];
/// The agent: a bundle's policy or an oracle.
enum Agent {
    /// The policy, and whether it has the stop/go stage.
    Bundle(Box<TractPolicy>, bool),
    Oracle(Oracle),
}

pub fn benchmark(args: BenchmarkArgs) -> Result<()> {
    let (cfg, db, map) = args.vehicle.load()?;
    let iface = Interface { cfg, db, map };
    let name = match (&args.name, &args.bundle, args.oracle) {
        (Some(n), _, _) => n.clone(),
        (None, Some(b), _) => b
            .canonicalize()
            .ok()
            .and_then(|p| p.file_name().map(|f| f.to_string_lossy().into_owned()))
            .unwrap_or_else(|| "model".into()),
        (None, None, Some(k)) => k.name().to_string(),
        (None, None, None) => bail!("give --bundle or --oracle"),
    };
    check_name(&name).map_err(|e| {
        anyhow::anyhow!(
            "the agent's name {e}{}",
            if args.name.is_none() {
                "; give --name"
            } else {
                ""
            }
        )
    })?;
    // Refuse a bad bundle before any work.
    let size = (800, 600);
    let bundle_sha256 = match &args.bundle {
        Some(b) => {
            TractPolicy::load(b, size.0, size.1)?;
            Some(manifest_sha256(b)?)
        }
        None => None,
    };
    let key = RunKey {
        agent: name.clone(),
        bundle_sha256,
        oracle: args.oracle.map(|k| k.name().to_string()),
        suite: args.suite.name().to_string(),
        suite_seed: args.seed,
        time_limit_s: args.time_limit,
        recorded: args.record_data,
    };
    let towns: Vec<(Town, Vec<Solid>)> = [TownId::Town01, TownId::Town02]
        .into_iter()
        .map(|id| {
            let t = Town::build(id, args.seed)?;
            let s = buildings(&t);
            Ok((t, s))
        })
        .collect::<Result<_, statedrive::world::town::TownError>>()?;
    let town = |id: TownId| towns.iter().find(|(t, _)| t.id == id);
    let routes =
        |id: TownId| town(id).map_or(Vec::new(), |(t, _)| args.suite.routes_of(t, args.seed));
    let all = args.suite.episodes(args.seed, &routes);
    let (si, sn) = args.shard.unwrap_or((0, 1));
    let mine: Vec<&EpisodeSpec> = all
        .iter()
        .enumerate()
        .filter(|(k, e)| {
            *k as u64 % sn == si
                && (args.only.is_empty() || args.only.iter().any(|o| e.id.contains(o.as_str())))
        })
        .map(|(_, e)| e)
        .collect();
    if mine.is_empty() {
        bail!(
            "no episode of {} matches{}",
            args.suite.name(),
            if args.only.is_empty() {
                String::new()
            } else {
                format!(" --only {}", args.only.join(", "))
            }
        );
    }
    let matched = mine.len();
    let root = args.out.join(&name);
    std::fs::create_dir_all(&root).with_context(|| format!("{}: cannot create", root.display()))?;
    let mut todo: Vec<&EpisodeSpec> = Vec::new();
    for e in mine {
        let dir = root.join(&e.id);
        if !dir.exists() {
            todo.push(e);
            continue;
        }
        match read_episode(&dir) {
            Ok((_, theirs)) => {
                if let Some((field, was, now)) = key.differs(&theirs) {
                    bail!(
                        "{}: driven by another run ({field} {was}; this run's is {now}): \
                         give another --out or --name",
                        dir.display()
                    );
                }
            }
            Err(why) => {
                eprintln!(
                    "world benchmark: {}: not complete ({why}): driving it again",
                    e.id
                );
                todo.push(e);
            }
        }
    }
    let total = todo.len();
    let next = AtomicUsize::new(0);
    let finished = AtomicUsize::new(0);
    let frames = std::sync::Arc::new(AtomicUsize::new(0));
    let bar = std::sync::Arc::new(Bar::new());
    let started = std::time::Instant::now();
    crate::jobs::on_threads(args.jobs, total, |stopped| {
                    let mut agent = match (&args.bundle, args.oracle) {
                        (Some(b), _) => {
                            let (bundle, p) = TractPolicy::load(b, size.0, size.1)?;
                            Agent::Bundle(Box::new(p), bundle.manifest().model.has_stop_stage())
                        }
                        (None, Some(k)) => Agent::Oracle(Oracle::new(k)),
                        (None, None) => bail!("give --bundle or --oracle"),
                    };
                    loop {
                        if stopped() {
                            return Ok(());
                        }
                        let k = next.fetch_add(1, Ordering::SeqCst);
                        let Some(spec) = todo.get(k) else { return Ok(()) };
                        let Some((t, statics)) = town(spec.condition.town) else {
                            bail!("{}: no town", spec.id);
                        };
                        let (count, shown) = (frames.clone(), bar.clone());
                        let done = finished.load(Ordering::Relaxed);
                        let progress = Box::new(move || {
                            let n = count.fetch_add(1, Ordering::Relaxed) + 1;
                            shown.show(done, total, n);
                        });
                        let t0 = std::time::Instant::now();
                        let score = episode(&root, spec, t, statics, &iface, &mut agent, &key, &args, progress)?;
                        bar.clear();
                        eprintln!(
                            "world benchmark: {name} {} ({}/{total}): {}{}{}, {:.0} s of {:.0}, {:.0} % of {:.0} m, {} red lights, {:.1} s wall",
                            spec.id,
                            k + 1,
                            score.outcome.name(),
                            score.collision.as_deref().map(|c| format!(" ({c})")).unwrap_or_default(),
                            if score.inertia { ", inertia" } else { "" },
                            score.time_s,
                            score.timeout_s,
                            100.0 * score.completion,
                            score.route_m,
                            score.red_lights,
                            t0.elapsed().as_secs_f64(),
                        );
                        finished.fetch_add(1, Ordering::Relaxed);
                    }
    })
    .inspect_err(|_| bar.clear())?;
    bar.clear();
    eprintln!(
        "world benchmark: {name}: {total} episode(s) driven in {:.0} s ({} already there)",
        started.elapsed().as_secs_f64(),
        matched - total
    );
    write_report(&args.out)
}

/// Drive one episode and write its folder.
#[allow(clippy::too_many_arguments)]
fn episode(
    root: &Path,
    spec: &EpisodeSpec,
    town: &Town,
    statics: &[Solid],
    iface: &Interface,
    agent: &mut Agent,
    key: &RunKey,
    args: &BenchmarkArgs,
    progress: Box<dyn FnMut() + Send>,
) -> Result<Score> {
    let out = OutputDir::create(&root.join(&spec.id), &OUTPUTS)?;
    let dir = out.path().to_path_buf();
    // A bundle's attention maps go on explain.png; an oracle has none.
    let explain = match agent {
        Agent::Bundle(p, two_stage) => Some((
            statedrive::explain::View {
                crop: p.crop_box(),
                grid: p.token_grid(),
            },
            *two_stage,
        )),
        Agent::Oracle(_) => None,
    };
    let mut writer = EpisodeWriter::create_explained(&dir, args.record_data, progress, explain)?;
    let scenario = Scenario {
        route: spec.route.clone(),
        weather: spec.weather,
        density: spec.task,
        seed: spec.seed,
        time_limit_s: args.time_limit,
    };
    let t0 = std::time::Instant::now();
    let score = match agent {
        Agent::Bundle(p, _) => run(
            town,
            statics,
            &scenario,
            &mut **p,
            iface,
            &mut |_| {},
            &mut writer,
        ),
        Agent::Oracle(o) => {
            let mut observe = o.observer();
            run(
                town,
                statics,
                &scenario,
                o,
                iface,
                &mut observe,
                &mut writer,
            )
        }
    };
    let wall = t0.elapsed().as_secs_f64();
    writer.finish(&dir, recorded_meta(spec, key, &score))?;
    let bundle = args.bundle.as_ref().map(|b| b.display().to_string());
    let doc = score_document(spec, key, &score, wall, bundle.as_deref());
    let p = dir.join("score.json");
    std::fs::write(&p, serde_json::to_string_pretty(&doc)? + "\n")
        .with_context(|| format!("{}: cannot write", p.display()))?;
    out.commit()?;
    Ok(score)
}

fn run<P: Policy>(
    town: &Town,
    statics: &[Solid],
    scenario: &Scenario,
    policy: &mut P,
    iface: &Interface,
    observe: &mut dyn FnMut(&Episode<'_>),
    sink: &mut dyn Sink,
) -> Score {
    drive(town, statics, scenario, policy, iface, observe, sink)
}

/// The sha256 of a bundle's `manifest.json`, which holds every part's hash.
fn manifest_sha256(bundle: &Path) -> Result<String> {
    use sha2::{Digest, Sha256};
    let bytes = statedrive::files::read(&bundle.join("manifest.json"), 1 << 20)?;
    Ok(hex::encode(Sha256::digest(&bytes)))
}

/// Every complete episode under `out/AGENT/EPISODE/`, and why each other
/// visible episode folder is not complete.
fn read_scores(out: &Path) -> Result<(Vec<Scored>, Vec<String>)> {
    let mut scores = Vec::new();
    let mut incomplete = Vec::new();
    for agent in visible_dirs(out).map_err(anyhow::Error::msg)? {
        for ep in visible_dirs(&agent).map_err(anyhow::Error::msg)? {
            match read_episode(&ep) {
                Ok((scored, _)) => scores.push(scored),
                Err(why) => incomplete.push(why),
            }
        }
    }
    Ok((scores, incomplete))
}

fn write_report(out: &Path) -> Result<()> {
    let (scores, incomplete) = read_scores(out)?;
    for why in &incomplete {
        eprintln!("world report: left out, not complete: {why}");
    }
    if scores.is_empty() {
        bail!(
            "{}: no complete episode (AGENT/EPISODE/score.json and its files) under it",
            out.display()
        );
    }
    let mut text = String::new();
    let _ = writeln!(
        text,
        "# Closed-loop benchmark: {}\n\n{} episode(s).\n",
        out.display(),
        scores.len()
    );
    if !incomplete.is_empty() {
        let _ = writeln!(
            text,
            "{} incomplete episode folder(s) left out (drive them again with the same command).\n",
            incomplete.len()
        );
    }
    text.push_str(&report(&scores, &["expert"]));
    let p = out.join("report.md");
    if std::fs::symlink_metadata(&p).is_ok_and(|m| !m.is_file()) {
        bail!(
            "{}: not a regular file; refusing to replace it",
            p.display()
        );
    }
    std::fs::write(&p, &text).with_context(|| format!("{}: cannot write", p.display()))?;
    print!("{text}");
    Ok(())
}

pub fn report_cmd(args: ReportArgs) -> Result<()> {
    write_report(&args.out)
}
