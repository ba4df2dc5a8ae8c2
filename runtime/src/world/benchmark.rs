//! The closed-loop benchmark in NoCrash's form: which episodes a suite has,
//! and the tables its scores make.
//!
//! Owns [`Suite`] (`nocrash`: 25 routes per town, every weather of each
//! condition, as NoCrash runs them; `nocrash-small`: 3 routes per town, one
//! weather per route, the condition's weathers in turn), the four
//! [`Condition`]s (training town and weathers; new weathers; new town; new
//! town and weathers), the three tasks (empty, regular, dense:
//! [`Density`]), [`Suite::episodes`] (every [`EpisodeSpec`] of a suite, in
//! one order, each with its own seed) and [`report`] (the success table in
//! the paper's layout and the infractions table, as Markdown, from the
//! scores of any number of agents), and [`Staged`]: one episode of a
//! suite with its town built, for a caller that drives one by name.
//!
//! **Routes** are ours, not NoCrash's poses (this world's towns are not
//! CARLA's): per town, drawn from the suite's seed as data collection draws
//! them, 150 to 600 m long, the same routes for every task, weather and
//! agent. An episode's traffic and lights come from a seed of its own, the
//! same for every agent, so two agents meet the same world. Towns are built
//! with the suite's seed (the buildings; the roads are the town's).
//! Pure computation: no I/O, no clock, never panics.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use crate::world::camera::Camera;
use crate::world::draw::{Draw, stream};
use crate::world::drive::{Live, Scenario, Score};
use crate::world::episode::{Route, draw_route};
use crate::world::render::{Solid, buildings};
use crate::world::town::{Town, TownError, TownId};
use crate::world::traffic::Density;
use crate::world::weather::Weather;

/// The shortest route, m.
pub const MIN_ROUTE: f64 = 150.0;
/// The longest route, m (bounds the time-out: 600 m is 452 s).
pub const MAX_ROUTE: f64 = 600.0;

/// A benchmark suite.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Suite {
    /// NoCrash's size: 25 routes per town, every weather of each condition.
    NoCrash,
    /// 3 routes per town, one weather per route.
    NoCrashSmall,
}

/// A condition: a town and a set of weathers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Condition {
    /// Its name in files.
    pub name: &'static str,
    /// Its title in tables.
    pub title: &'static str,
    /// The town.
    pub town: TownId,
    /// The weathers (CARLA ids).
    pub weathers: &'static [u8],
}

/// NoCrash's four conditions.
pub const CONDITIONS: [Condition; 4] = [
    Condition {
        name: "training",
        title: "Training conditions",
        town: TownId::Town01,
        weathers: &Weather::TRAINING,
    },
    Condition {
        name: "new-weather",
        title: "New weather",
        town: TownId::Town01,
        weathers: &Weather::NEW,
    },
    Condition {
        name: "new-town",
        title: "New town",
        town: TownId::Town02,
        weathers: &Weather::TRAINING,
    },
    Condition {
        name: "new-town-weather",
        title: "New weather & new town",
        town: TownId::Town02,
        weathers: &Weather::NEW,
    },
];

/// The tasks, in the tables' order.
pub const TASKS: [Density; 3] = [Density::Empty, Density::Regular, Density::Dense];

/// One episode of a suite.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSpec {
    /// Its name: `condition-task-rNN-wW`, unique in the suite.
    pub id: String,
    /// The condition.
    pub condition: Condition,
    /// The task.
    pub task: Density,
    /// The route's number in its town.
    pub route_index: usize,
    /// The route.
    pub route: Route,
    /// The weather.
    pub weather: Weather,
    /// The traffic's seed.
    pub seed: u64,
}

/// One episode of a suite, staged: its town built with the suite's seed,
/// the town's buildings and the scenario (`statedrive sim --world`, which
/// drives one episode on a real bus).
pub struct Staged {
    /// The episode's town.
    pub town: Town,
    /// Its buildings.
    pub statics: Vec<Solid>,
    /// The episode.
    pub scenario: Scenario,
    /// Its name in the suite.
    pub id: String,
}

/// An episode that could not be staged.
#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// A town would not build.
    #[error(transparent)]
    Town(#[from] TownError),
    /// The suite has no episode of that name.
    #[error("{id:?}: not an episode of the {suite} suite (e.g. training-empty-r00-w1)")]
    Unknown {
        /// The name asked for.
        id: String,
        /// The suite's name.
        suite: &'static str,
    },
}

impl Staged {
    /// The episode `id` of `suite` at suite seed `seed`.
    pub fn load(suite: Suite, id: &str, seed: u64) -> Result<Staged, StageError> {
        let towns: Vec<Town> = [TownId::Town01, TownId::Town02]
            .into_iter()
            .map(|t| Town::build(t, seed))
            .collect::<Result<_, _>>()?;
        let routes = |t: TownId| {
            towns
                .iter()
                .find(|x| x.id == t)
                .map_or(Vec::new(), |x| suite.routes_of(x, seed))
        };
        let unknown = || StageError::Unknown {
            id: id.to_string(),
            suite: suite.name(),
        };
        let spec = suite
            .episodes(seed, &routes)
            .into_iter()
            .find(|e| e.id == id)
            .ok_or_else(unknown)?;
        let town = towns
            .into_iter()
            .find(|t| t.id == spec.condition.town)
            .ok_or_else(unknown)?;
        let statics = buildings(&town);
        Ok(Staged {
            town,
            statics,
            scenario: Scenario {
                route: spec.route,
                weather: spec.weather,
                density: spec.task,
                seed: spec.seed,
                time_limit_s: None,
            },
            id: spec.id,
        })
    }

    /// The episode live, seen by the central camera at `width × height`
    /// and `fps`.
    pub fn live(&self, width: usize, height: usize, fps: f64) -> Live<'_> {
        let camera = Camera {
            width: width as u32,
            height: height as u32,
            ..Camera::carla100_central()
        };
        Live::new(&self.town, &self.statics, &self.scenario, camera, fps)
    }
}

impl Suite {
    /// The suite named `s` (`nocrash`, `nocrash-small`).
    pub fn parse(s: &str) -> Option<Suite> {
        match s {
            "nocrash" => Some(Suite::NoCrash),
            "nocrash-small" => Some(Suite::NoCrashSmall),
            _ => None,
        }
    }

    /// Its name.
    pub const fn name(self) -> &'static str {
        match self {
            Suite::NoCrash => "nocrash",
            Suite::NoCrashSmall => "nocrash-small",
        }
    }

    /// Routes per town.
    pub const fn routes(self) -> usize {
        match self {
            Suite::NoCrash => 25,
            Suite::NoCrashSmall => 3,
        }
    }

    /// The routes of `town` (built with the suite's seed), drawn from `seed`.
    pub fn routes_of(self, town: &Town, seed: u64) -> Vec<Route> {
        let mut d = Draw::new(seed ^ (town.id as u64 + 1) << 32, stream::ROUTES);
        let mut out = Vec::with_capacity(self.routes());
        for _ in 0..self.routes() * 100 {
            if out.len() == self.routes() {
                break;
            }
            if let Some(r) = draw_route(town, &mut d, MIN_ROUTE)
                && r.length(town) <= MAX_ROUTE
            {
                out.push(r);
            }
        }
        out
    }

    /// Every episode, given the routes of each town
    /// (`routes(town) = Suite::routes_of(&town, seed)`), in order:
    /// condition, task, route, weather.
    pub fn episodes(self, seed: u64, routes: &dyn Fn(TownId) -> Vec<Route>) -> Vec<EpisodeSpec> {
        let mut out = Vec::new();
        for condition in CONDITIONS {
            let town_routes = routes(condition.town);
            for task in TASKS {
                for (k, route) in town_routes.iter().enumerate() {
                    let weathers: Vec<u8> = match self {
                        Suite::NoCrash => condition.weathers.to_vec(),
                        Suite::NoCrashSmall => {
                            vec![condition.weathers[k % condition.weathers.len()]]
                        }
                    };
                    for w in weathers {
                        let Some(weather) = Weather::by_id(w) else {
                            continue;
                        };
                        let mut d = Draw::new(
                            seed ^ (condition.town as u64 + 1) << 40
                                ^ (task as u64 + 1) << 48
                                ^ (k as u64) << 8
                                ^ u64::from(w),
                            stream::ROUTES,
                        );
                        out.push(EpisodeSpec {
                            id: format!("{}-{}-r{k:02}-w{w}", condition.name, task.name()),
                            condition,
                            task,
                            route_index: k,
                            route: route.clone(),
                            weather,
                            seed: (d.unit() * (1u64 << 53) as f64) as u64,
                        });
                    }
                }
            }
        }
        out
    }
}

/// One scored episode, as the report reads it back.
#[derive(Debug, Clone, PartialEq)]
pub struct Scored {
    /// The agent's name.
    pub agent: String,
    /// The condition's name.
    pub condition: String,
    /// The task's name.
    pub task: String,
    /// The score.
    pub score: Score,
    /// The wall time the episode took to drive, s (0 when not recorded).
    pub wall_s: f64,
}

/// The Wilson score interval of `k` successes in `n` trials at 95 %, as
/// shares (0–1); `(0, 1)` for no trials.
pub fn wilson(k: u32, n: u32) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n) = (f64::from(k.min(n)), f64::from(n));
    let z = 1.959_964;
    let p = k / n;
    let d = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / d;
    let half = z * (p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt() / d;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// One cell's sums. Every count is u64 and adds saturating: scores are
/// range-checked when read ([`Score::check`]: each counter at most
/// `MAX_COUNT`), so no sum of any number of them wraps.
#[derive(Default, Clone, Copy)]
struct Cell {
    n: u64,
    success: u64,
    pedestrian: u64,
    vehicle: u64,
    other: u64,
    timeout: u64,
    inertia: u64,
    red_lights: u64,
    lights: u64,
    lane: u64,
    sidewalk: u64,
    completion: f64,
    wall_s: f64,
    km: f64,
    disengagements: u64,
    incoherent: u64,
    ticks: u64,
}

impl Cell {
    fn add(&mut self, s: &Score, wall_s: f64) {
        use crate::world::drive::Outcome;
        let inc = |v: &mut u64, by: u64| *v = v.saturating_add(by);
        self.wall_s += wall_s;
        inc(&mut self.n, 1);
        inc(&mut self.success, u64::from(s.outcome == Outcome::Success));
        inc(&mut self.timeout, u64::from(s.outcome == Outcome::Timeout));
        inc(
            &mut self.inertia,
            u64::from(s.outcome == Outcome::Timeout && s.inertia),
        );
        match s.collision.as_deref() {
            Some("pedestrian") => inc(&mut self.pedestrian, 1),
            Some("vehicle") => inc(&mut self.vehicle, 1),
            Some(_) => inc(&mut self.other, 1),
            None => {}
        }
        inc(&mut self.red_lights, u64::from(s.red_lights));
        inc(&mut self.lights, u64::from(s.lights_crossed));
        inc(&mut self.lane, u64::from(s.lane_invasions));
        inc(&mut self.sidewalk, u64::from(s.sidewalk_invasions));
        self.completion += s.completion;
        self.km += s.distance_m / 1000.0;
        inc(&mut self.disengagements, u64::from(s.disengagements));
        inc(
            &mut self.incoherent,
            s.interventions
                .iter()
                .find(|(n, _)| *n == "incoherent")
                .map_or(0, |(_, k)| *k),
        );
        inc(&mut self.ticks, s.ticks);
    }

    fn pct(&self, k: u64) -> String {
        if self.n == 0 {
            "–".into()
        } else {
            format!("{:.0}", 100.0 * k as f64 / self.n as f64)
        }
    }
}

/// The success table (per agent: each condition's empty, regular and dense
/// success %, and the episodes behind each) and the infractions table (per
/// agent and task, all conditions: how episodes ended, inertia, red
/// lights, invasions, completion, distance, the guard's part), as Markdown.
/// Agents appear in `order` first, then any other in name order.
pub fn report(scores: &[Scored], order: &[&str]) -> String {
    let mut agents: Vec<String> = order
        .iter()
        .filter(|a| scores.iter().any(|s| s.agent == **a))
        .map(|a| a.to_string())
        .collect();
    let mut rest: Vec<String> = scores
        .iter()
        .map(|s| s.agent.clone())
        .filter(|a| !agents.contains(a))
        .collect();
    rest.sort();
    rest.dedup();
    agents.extend(rest);
    let mut cells: BTreeMap<(String, String, String), Cell> = BTreeMap::new();
    for s in scores {
        cells
            .entry((s.agent.clone(), s.condition.clone(), s.task.clone()))
            .or_default()
            .add(&s.score, s.wall_s);
        cells
            .entry((s.agent.clone(), "all".into(), s.task.clone()))
            .or_default()
            .add(&s.score, s.wall_s);
        cells
            .entry((s.agent.clone(), "all".into(), "all".into()))
            .or_default()
            .add(&s.score, s.wall_s);
    }
    let get = |a: &str, c: &str, t: &str| {
        cells
            .get(&(a.to_string(), c.to_string(), t.to_string()))
            .copied()
            .unwrap_or_default()
    };
    let mut out = String::new();
    let _ = writeln!(out, "Success rate, % (episodes in brackets)\n");
    let _ = writeln!(out, "| agent | condition | empty | regular | dense |");
    let _ = writeln!(out, "|---|---|---:|---:|---:|");
    for a in &agents {
        for c in CONDITIONS {
            let _ = write!(out, "| {a} | {} |", c.title);
            for t in TASKS {
                let cell = get(a, c.name, t.name());
                let _ = write!(out, " {} ({}) |", cell.pct(cell.success), cell.n);
            }
            let _ = writeln!(out);
        }
    }
    let _ = writeln!(
        out,
        "\nHow episodes ended and what happened on the way (all conditions)\n"
    );
    let _ = writeln!(
        out,
        "| agent | task | episodes | success | pedestrian col. | vehicle col. | other col. | \
         time-out | of which inertia | red lights / lights crossed | lane inv. | sidewalk inv. | completion % | \
         km | disengagements | incoherent ticks % |"
    );
    let _ = writeln!(
        out,
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    );
    for a in &agents {
        for t in TASKS {
            let c = get(a, "all", t.name());
            if c.n == 0 {
                continue;
            }
            let _ = writeln!(
                out,
                "| {a} | {} | {} | {} | {} | {} | {} | {} | {} | {} / {} | {} | {} | {:.0} | {:.2} | {} | {:.1} |",
                t.name(),
                c.n,
                c.success,
                c.pedestrian,
                c.vehicle,
                c.other,
                c.timeout,
                c.inertia,
                c.red_lights,
                c.lights,
                c.lane,
                c.sidewalk,
                100.0 * c.completion / c.n as f64,
                c.km,
                c.disengagements,
                100.0 * c.incoherent as f64 / c.ticks.max(1) as f64,
            );
        }
    }
    let _ = writeln!(
        out,
        "\nIn all (success with its 95 % Wilson interval; inertia: time-outs after 8 s still with \
         nothing to stop for, as a share of episodes; red lights as a share of the lights crossed)\n"
    );
    let _ = writeln!(
        out,
        "| agent | episodes | success % | inertia % | red lights % of lights | wall time s |"
    );
    let _ = writeln!(out, "|---|---:|---:|---:|---:|---:|");
    for a in &agents {
        let c = get(a, "all", "all");
        if c.n == 0 {
            continue;
        }
        let (lo, hi) = wilson(
            u32::try_from(c.success).unwrap_or(u32::MAX),
            u32::try_from(c.n).unwrap_or(u32::MAX),
        );
        let red = if c.lights == 0 {
            "– (0 lights)".to_string()
        } else {
            format!(
                "{:.0} ({} / {})",
                100.0 * c.red_lights as f64 / c.lights as f64,
                c.red_lights,
                c.lights
            )
        };
        let _ = writeln!(
            out,
            "| {a} | {} | {} ({:.0}–{:.0}) | {} | {red} | {:.0} |",
            c.n,
            c.pct(c.success),
            100.0 * lo,
            100.0 * hi,
            c.pct(c.inertia),
            c.wall_s,
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_small_suite_has_every_condition_task_and_route_once_with_one_world_each() {
        let towns: Vec<Town> = [TownId::Town01, TownId::Town02]
            .into_iter()
            .map(|t| Town::build(t, 1).unwrap())
            .collect();
        let routes = |id: TownId| {
            let t = towns.iter().find(|t| t.id == id).unwrap();
            Suite::NoCrashSmall.routes_of(t, 1)
        };
        let eps = Suite::NoCrashSmall.episodes(1, &routes);
        assert_eq!(eps.len(), 4 * 3 * 3);
        let mut ids: Vec<&str> = eps.iter().map(|e| e.id.as_str()).collect();
        ids.sort_unstable();
        ids.dedup();
        assert_eq!(ids.len(), eps.len(), "unique ids");
        for e in &eps {
            let town = towns.iter().find(|t| t.id == e.condition.town).unwrap();
            let len = e.route.length(town);
            assert!((MIN_ROUTE..=MAX_ROUTE).contains(&len), "{}: {len}", e.id);
            assert!(e.condition.weathers.contains(&e.weather.id));
        }
        // One route set per town, shared by the tasks; seeds differ.
        assert_eq!(eps[0].route, eps[3].route);
        assert_ne!(eps[0].seed, eps[3].seed);
        // The same suite again is the same suite.
        assert_eq!(eps, Suite::NoCrashSmall.episodes(1, &routes));
        // The full suite runs every weather of a condition.
        let full = Suite::NoCrash.episodes(1, &routes);
        assert_eq!(full.len(), 3 * 3 * (4 + 2 + 4 + 2));
    }

    fn score(
        outcome: crate::world::drive::Outcome,
        collision: Option<&str>,
        inertia: bool,
    ) -> Score {
        Score {
            outcome,
            collision: collision.map(str::to_string),
            inertia,
            inertia_at_s: inertia.then_some(8.0),
            time_s: 10.0,
            timeout_s: 100.0,
            route_m: 200.0,
            completion: 0.5,
            distance_m: 100.0,
            red_lights: 1,
            lights_crossed: 4,
            lane_invasions: 0,
            sidewalk_invasions: 2,
            otherlane_max: 0.0,
            offroad_max: 0.5,
            impulse: [0.0; 3],
            ticks: 100,
            engaged_ticks: 100,
            disengagements: 0,
            guard_inertia_events: 0,
            interventions: vec![("incoherent".into(), 10)],
            faults: vec![],
            vehicle_frames: 0,
            drive_frames: 0,
            bad_runtime_frames: 0,
            rx_rejects: 0,
            shadow: Default::default(),
        }
    }

    #[test]
    fn the_tables_count_each_agent_condition_and_task_apart() {
        use crate::world::drive::Outcome::{Collision, Success, Timeout};
        let at = |agent: &str, condition: &str, task: &str, score: Score| Scored {
            agent: agent.into(),
            condition: condition.into(),
            task: task.into(),
            score,
            wall_s: 2.0,
        };
        let scores = vec![
            at("m", "training", "empty", score(Success, None, false)),
            at("m", "training", "empty", score(Timeout, None, true)),
            at(
                "m",
                "new-town",
                "dense",
                score(Collision, Some("pedestrian"), false),
            ),
            at("expert", "training", "empty", score(Success, None, false)),
        ];
        let t = report(&scores, &["expert"]);
        let lines: Vec<&str> = t.lines().collect();
        let row = |prefix: &str| *lines.iter().find(|l| l.starts_with(prefix)).unwrap();
        assert_eq!(
            row("| m | Training conditions |"),
            "| m | Training conditions | 50 (2) | – (0) | – (0) |"
        );
        assert_eq!(
            row("| m | New town |"),
            "| m | New town | – (0) | – (0) | 0 (1) |"
        );
        assert!(
            t.find("| expert |").unwrap() < t.find("| m |").unwrap(),
            "the order asked for"
        );
        // episodes, success, ped., veh., other, time-out, inertia, red, lane, sidewalk, completion, km
        assert!(
            row("| m | empty |").starts_with(
                "| m | empty | 2 | 1 | 0 | 0 | 0 | 1 | 1 | 2 / 8 | 0 | 4 | 50 | 0.20 | 0 | 10.0 |"
            ),
            "{t}"
        );
        assert!(
            row("| m | dense |").starts_with("| m | dense | 1 | 0 | 1 | 0 | 0 | 0 | 0 | 1 / 4 |"),
            "{t}"
        );
        // In all: 1 success in 3, one inertia failure, 3 red lights of 12 crossed, 6 s.
        assert_eq!(
            row("| m | 3 |"),
            "| m | 3 | 33 (6–79) | 33 | 25 (3 / 12) | 6 |",
            "{t}"
        );
    }

    #[test]
    fn wilson_intervals_are_the_textbook_ones() {
        let (lo, hi) = wilson(9, 10);
        assert!(
            (lo - 0.5958).abs() < 1e-3 && (hi - 0.9821).abs() < 1e-3,
            "{lo} {hi}"
        );
        assert_eq!(wilson(0, 0), (0.0, 1.0));
        let (lo, hi) = wilson(0, 3);
        assert!(lo == 0.0 && (hi - 0.5615).abs() < 1e-3, "{hi}");
        let (lo, hi) = wilson(30, 30);
        assert!((lo - 0.8865).abs() < 1e-3 && hi == 1.0, "{lo}");
    }
}
