//! An episode: the ego car on a route through a town full of traffic,
//! stepped on the simulation clock, with what CARLA measures each tick.
//!
//! Owns [`Route`] (the lanes and connectors from a start to a goal, planned
//! by shortest length, [`plan`]), [`Measurements`] (CARLA 0.8's player
//! measurements the world can give: collisions as accumulated impulse in
//! kg·m/s against vehicles, pedestrians and everything else, the share of
//! the car in the other lane and off the road, and the red lights crossed)
//! and [`Episode`], whose [`Episode::step`] moves the ego car by its
//! controls, the traffic around it, and measures. The high-level command
//! ([`Episode::command`]) is CARLA 0.8's planner's: the turn of the next
//! junction on the route (3 left, 4 right, 5 straight) from 25 m before its
//! stop line until the car has left the junction, 2 (follow lane)
//! elsewhere, 0 within 2 m of the goal (NoCrash's success radius).
//!
//! Collisions are found between boxes (the separating-axis test): the ego
//! car against vehicles, pedestrians, buildings and light poles; each tick
//! of contact adds the car's mass (1000 kg, CARLA's default vehicle mass)
//! times the speed at which they meet, as CARLA accumulates impulses, and
//! contacts below 1 km/h count nothing ("collisions are not annotated if
//! the vehicle is not moving"). A red light is crossed when the car's
//! front crosses its lane's stop line, toward the route's connector, while
//! that lane's light is red.
//! [`Episode::new`] allocates; [`Episode::step`] allocates nothing.

use crate::camera::Pose;
use crate::classes::LightState;
use crate::map::Surface;
use crate::render::Solid;
use crate::town::{Town, Turn};
use crate::traffic::{Ego, On, PEDESTRIAN_SIZE, Traffic, VEHICLE_SIZE, locate, piece};
use crate::vehicle::{Car, CarState, Control, Dynamics};

/// The ego car's mass, kg (CARLA's default vehicle's).
pub const MASS: f64 = 1000.0;
/// The goal is reached within this distance, m (NoCrash's).
pub const GOAL_RADIUS: f64 = 2.0;
/// A junction's command is given from this far before its stop line, m.
pub const COMMAND_AHEAD: f64 = 25.0;

/// A route: lanes and connectors in driving order, starting and ending on
/// a lane.
#[derive(Debug, Clone, PartialEq)]
pub struct Route {
    /// The pieces, alternately lanes and connectors.
    pub pieces: Vec<On>,
    /// Where on the first lane it starts, m.
    pub start_s: f64,
    /// Where on the last lane it ends, m.
    pub goal_s: f64,
}

impl Route {
    /// The start pose.
    pub fn start(&self, town: &Town) -> Pose {
        let (p, yaw) = piece(town, self.pieces[0]).at(self.start_s);
        Pose {
            x: p[0],
            y: p[1],
            yaw,
        }
    }

    /// The goal point.
    pub fn goal(&self, town: &Town) -> [f64; 2] {
        piece(town, self.pieces[self.pieces.len() - 1])
            .at(self.goal_s)
            .0
    }

    /// Its length, m.
    pub fn length(&self, town: &Town) -> f64 {
        let total: f64 = self.pieces.iter().map(|&p| piece(town, p).length()).sum();
        let last = piece(town, self.pieces[self.pieces.len() - 1]).length();
        total - self.start_s - (last - self.goal_s)
    }
}

/// The shortest route from `s_from` along lane `from` to `s_to` along lane
/// `to` (Dijkstra over lanes; a route to the same lane ahead is that lane
/// alone); `None` when there is none or a lane does not exist.
pub fn plan(town: &Town, from: usize, s_from: f64, to: usize, s_to: f64) -> Option<Route> {
    let n = town.lanes.len();
    if from >= n || to >= n {
        return None;
    }
    if from == to && s_to > s_from {
        return Some(Route {
            pieces: vec![On::Lane(from)],
            start_s: s_from,
            goal_s: s_to,
        });
    }
    let mut dist = vec![f64::INFINITY; n];
    let mut via: Vec<Option<usize>> = vec![None; n];
    let mut done = vec![false; n];
    dist[from] = 0.0;
    loop {
        let mut best = None;
        for i in 0..n {
            if !done[i] && dist[i].is_finite() && best.is_none_or(|b: usize| dist[i] < dist[b]) {
                best = Some(i);
            }
        }
        let Some(i) = best else { break };
        done[i] = true;
        if i == to && i != from {
            break;
        }
        for &c in &town.lanes[i].next {
            let con = &town.connectors[c];
            let d = dist[i] + con.piece.length() + town.lanes[con.to].piece.length();
            // Reaching the start lane again is the way back onto it.
            if con.to == from && to == from {
                if d < dist[from] || via[from].is_none() {
                    via[from] = Some(c);
                    dist[from] = d;
                    done[from] = true;
                }
                continue;
            }
            if d < dist[con.to] {
                dist[con.to] = d;
                via[con.to] = Some(c);
            }
        }
        if to == from && via[from].is_some() {
            break;
        }
    }
    let mut pieces = vec![On::Lane(to)];
    let mut lane = to;
    for _ in 0..=n {
        let c = via[lane]?;
        pieces.push(On::Connector(c));
        lane = town.connectors[c].from;
        pieces.push(On::Lane(lane));
        if lane == from {
            pieces.reverse();
            return Some(Route {
                pieces,
                start_s: s_from,
                goal_s: s_to,
            });
        }
    }
    None
}

/// A route of at least `min_length` metres between two lanes drawn from
/// `draw` (starting 20–50 % along its first lane, ending 30–90 % along its
/// last); `None` when 200 draws find none.
pub fn draw_route(town: &Town, draw: &mut crate::draw::Draw, min_length: f64) -> Option<Route> {
    for _ in 0..200 {
        let (a, b) = (draw.below(town.lanes.len()), draw.below(town.lanes.len()));
        let (la, lb) = (town.lanes[a].piece.length(), town.lanes[b].piece.length());
        let (sa, sb) = (draw.uniform(0.2, 0.5) * la, draw.uniform(0.3, 0.9) * lb);
        if let Some(r) = plan(town, a, sa, b, sb).filter(|r| r.length(town) >= min_length) {
            return Some(r);
        }
    }
    None
}

/// What CARLA 0.8 measures of the player that the world can give.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Measurements {
    /// Accumulated impulse against vehicles, kg·m/s.
    pub collision_vehicles: f64,
    /// Against pedestrians, kg·m/s.
    pub collision_pedestrians: f64,
    /// Against anything else (buildings, poles), kg·m/s.
    pub collision_other: f64,
    /// Share of the car over the other lane, 0–1.
    pub intersection_otherlane: f64,
    /// Share of the car off the road (sidewalk, grass), 0–1.
    pub intersection_offroad: f64,
    /// Red lights crossed so far.
    pub red_lights: u32,
    /// Stop lines with a light (in any state) the car's front crossed so
    /// far: the lights it met, which `red_lights` is a share of.
    pub lights_crossed: u32,
}

impl Measurements {
    /// The kind of the collision counted, if any: `vehicle`,
    /// `pedestrian` or `other` (the first of them that has an impulse).
    pub fn collision_kind(&self) -> Option<&'static str> {
        if self.collision_vehicles > 0.0 {
            Some("vehicle")
        } else if self.collision_pedestrians > 0.0 {
            Some("pedestrian")
        } else if self.collision_other > 0.0 {
            Some("other")
        } else {
            None
        }
    }

    /// Whether any collision has been counted.
    pub fn collided(&self) -> bool {
        self.collision_vehicles > 0.0
            || self.collision_pedestrians > 0.0
            || self.collision_other > 0.0
    }
}

/// An episode in progress.
#[derive(Debug, Clone)]
pub struct Episode<'t> {
    /// The town.
    pub town: &'t Town,
    /// The other agents.
    pub traffic: Traffic,
    /// The ego car.
    pub ego: CarState,
    /// Its dynamics.
    pub dynamics: Dynamics,
    /// The route.
    pub route: Route,
    /// The piece of the route the car is on.
    pub progress: usize,
    /// Simulation time, s.
    pub time: f64,
    /// Ticks stepped.
    pub tick: u64,
    /// What has been measured so far.
    pub measurements: Measurements,
    /// Static obstacles: the buildings and the light poles.
    obstacles: Vec<Solid>,
}

impl<'t> Episode<'t> {
    /// An episode on `route` with `vehicles` and `pedestrians` drawn from
    /// `seed`; `buildings` are the town's as solids.
    pub fn new(
        town: &'t Town,
        route: Route,
        vehicles: usize,
        pedestrians: usize,
        seed: u64,
        buildings: &[Solid],
    ) -> Episode<'t> {
        let start = route.start(town);
        let traffic = Traffic::new(town, vehicles, pedestrians, seed, [start.x, start.y]);
        let mut obstacles = buildings.to_vec();
        obstacles.extend(
            traffic
                .lights
                .solids()
                .iter()
                .filter(|s| s.class == crate::classes::Class::Pole)
                .copied(),
        );
        Episode {
            town,
            traffic,
            ego: CarState::at_rest(start),
            dynamics: Dynamics::default(),
            route,
            progress: 0,
            time: 0.0,
            tick: 0,
            measurements: Measurements::default(),
            obstacles,
        }
    }

    /// The route piece the car is on and how far along it, m.
    pub fn place(&self) -> (usize, f64) {
        let on = self.route.pieces[self.progress];
        let (s, _) = piece(self.town, on).project([self.ego.pose.x, self.ego.pose.y]);
        (self.progress, s)
    }

    /// The distance left to the goal along the route, m.
    pub fn remaining(&self) -> f64 {
        let (k, s) = self.place();
        let pieces = &self.route.pieces;
        let mut d = -s;
        for (i, &p) in pieces.iter().enumerate().skip(k) {
            d += if i + 1 == pieces.len() {
                self.route.goal_s
            } else {
                piece(self.town, p).length()
            };
        }
        d.max(0.0)
    }

    /// Whether the goal is reached.
    pub fn at_goal(&self) -> bool {
        let g = self.route.goal(self.town);
        self.progress + 1 == self.route.pieces.len()
            && (self.ego.pose.x - g[0]).hypot(self.ego.pose.y - g[1]) < GOAL_RADIUS
    }

    /// CARLA 0.8's high-level command now.
    pub fn command(&self) -> u8 {
        if self.at_goal() {
            return 0;
        }
        let (k, s) = self.place();
        let pieces = &self.route.pieces;
        match pieces[k] {
            On::Connector(c) => self.town.connectors[c].turn.command(),
            On::Lane(l) => match pieces.get(k + 1) {
                Some(&On::Connector(c))
                    if self.town.lanes[l].piece.length() - s < COMMAND_AHEAD
                        && self.town.connectors[c].turn != Turn::Follow =>
                {
                    self.town.connectors[c].turn.command()
                }
                _ => Turn::Follow.command(),
            },
        }
    }

    /// The light the car drives toward: that at the end of its lane, when
    /// the route takes a connector there, and the distance from the car's
    /// front to the stop line, m.
    pub fn light_ahead(&self) -> Option<(LightState, f64)> {
        let On::Lane(l) = self.route.pieces[self.progress] else {
            return None;
        };
        let state = self.traffic.lights.state(l, self.time)?;
        Some((state, self.front_to_line(l)))
    }

    /// From the car's front to the end (the stop line) of lane `l`, m.
    fn front_to_line(&self, l: usize) -> f64 {
        let piece = &self.town.lanes[l].piece;
        let (s, _) = piece.project([self.ego.pose.x, self.ego.pose.y]);
        piece.length() - s - Car::LENGTH / 2.0
    }

    /// Advance by `dt` seconds with the car under `control`.
    pub fn step(&mut self, control: &Control, dt: f64) {
        // The light the car drives toward, and where its front is.
        let lane = match self.route.pieces[self.progress] {
            On::Lane(l) => Some(l),
            On::Connector(_) => None,
        };
        let before = self.light_ahead();
        self.dynamics.step(&mut self.ego, control, dt);
        self.time += dt;
        self.tick += 1;
        self.advance_progress();
        // A red light is run when the car's front crosses the stop line
        // while it is red (a car that entered on green and stopped over
        // the line, yielding, has not run the red that follows).
        if let (Some(l), Some((state, d))) = (lane, before)
            && d > 0.0
            && self.front_to_line(l) <= 0.0
        {
            self.measurements.lights_crossed = self.measurements.lights_crossed.saturating_add(1);
            if state == LightState::Red {
                self.measurements.red_lights = self.measurements.red_lights.saturating_add(1);
            }
        }
        let ego = self.ego_view();
        self.traffic.step(self.town, self.time, dt, &ego);
        self.measure();
    }

    /// The ego car as the traffic sees it.
    pub fn ego_view(&self) -> Ego {
        let pose = self.ego.pose;
        let next = match (
            self.route.pieces[self.progress],
            self.route.pieces.get(self.progress + 1),
        ) {
            (On::Lane(_), Some(&On::Connector(c))) => Some(c),
            _ => None,
        };
        Ego {
            place: locate(self.town, [pose.x, pose.y], pose.yaw).map(|(p, _)| p),
            next,
            at: [pose.x, pose.y],
            yaw: pose.yaw,
            speed: self.ego.speed,
        }
    }

    /// Move along the route when the car has passed the end of its piece.
    fn advance_progress(&mut self) {
        let p = [self.ego.pose.x, self.ego.pose.y];
        while self.progress + 1 < self.route.pieces.len() {
            let here = piece(self.town, self.route.pieces[self.progress]);
            let next = piece(self.town, self.route.pieces[self.progress + 1]);
            let (s, _) = here.project(p);
            let (s2, lat2) = next.project(p);
            if s >= here.length() - 1e-6
                || (s2 > 0.0 && lat2.abs() < 3.0 && s2 < next.length()) && s > here.length() - 2.0
            {
                self.progress += 1;
            } else {
                break;
            }
        }
    }

    fn measure(&mut self) {
        let pose = self.ego.pose;
        let me = Solid {
            centre: [pose.x, pose.y],
            yaw: pose.yaw,
            half: [Car::LENGTH / 2.0, Car::WIDTH / 2.0],
            z: [0.0, Car::HEIGHT],
            class: crate::classes::Class::Vehicle,
            colour: [0, 0, 0],
            light: LightState::NotALight,
            glow: false,
        };
        let impulse = if self.ego.speed * 3.6 < 1.0 {
            0.0
        } else {
            MASS * self.ego.speed
        };
        let m = &mut self.measurements;
        for v in &self.traffic.vehicles {
            let (c, h) = piece(self.town, v.place.on).at(v.place.s);
            if overlap(&me, c, h, [VEHICLE_SIZE[0] / 2.0, VEHICLE_SIZE[1] / 2.0]) {
                m.collision_vehicles += impulse;
            }
        }
        for p in &self.traffic.pedestrians {
            if overlap(
                &me,
                p.at,
                p.heading,
                [PEDESTRIAN_SIZE[0] / 2.0, PEDESTRIAN_SIZE[1] / 2.0],
            ) {
                m.collision_pedestrians += impulse;
            }
        }
        let reach = me.half[0].hypot(me.half[1]);
        for o in &self.obstacles {
            if (o.centre[0] - pose.x).hypot(o.centre[1] - pose.y)
                < reach + o.half[0].hypot(o.half[1])
                && overlap(&me, o.centre, o.yaw, o.half)
            {
                m.collision_other += impulse;
            }
        }
        // The car's footprint, sampled on a 5 × 3 grid.
        let (s, c) = pose.yaw.sin_cos();
        let (mut off, mut other, mut n) = (0, 0, 0);
        for a in [-0.8, -0.4, 0.0, 0.4, 0.8] {
            for b in [-0.8, 0.0, 0.8] {
                let (x, y) = (a * me.half[0], b * me.half[1]);
                let p = [pose.x + c * x - s * y, pose.y + s * x + c * y];
                n += 1;
                match self.town.map.at(p[0], p[1]) {
                    Surface::Asphalt
                    | Surface::LaneLine
                    | Surface::StopLine
                    | Surface::Crossing => {
                        // Over a lane heading the other way (not in a
                        // junction, where connectors cross).
                        if let Some((place, _)) =
                            locate(self.town, p, pose.yaw + std::f64::consts::PI)
                            && matches!(place.on, On::Lane(_))
                            && locate(self.town, p, pose.yaw).is_none_or(|(q, lat)| {
                                !matches!(q.on, On::Lane(_)) || lat.abs() > 2.0
                            })
                        {
                            other += 1;
                        }
                    }
                    _ => off += 1,
                }
            }
        }
        m.intersection_offroad = f64::from(off) / f64::from(n);
        m.intersection_otherlane = f64::from(other) / f64::from(n);
    }
}

/// Whether the upright box `a` overlaps the box at `centre`, heading
/// `yaw`, with half-extents `half` (footprints only; the separating-axis
/// test on the four edge normals).
fn overlap(a: &Solid, centre: [f64; 2], yaw: f64, half: [f64; 2]) -> bool {
    let axes = |yaw: f64| {
        let (s, c) = yaw.sin_cos();
        [[c, s], [-s, c]]
    };
    let (ea, eb) = (axes(a.yaw), axes(yaw));
    let d = [centre[0] - a.centre[0], centre[1] - a.centre[1]];
    let dot = |u: [f64; 2], v: [f64; 2]| u[0] * v[0] + u[1] * v[1];
    for axis in [ea[0], ea[1], eb[0], eb[1]] {
        let ra = a.half[0] * dot(ea[0], axis).abs() + a.half[1] * dot(ea[1], axis).abs();
        let rb = half[0] * dot(eb[0], axis).abs() + half[1] * dot(eb[1], axis).abs();
        if dot(d, axis).abs() > ra + rb {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::buildings;
    use crate::town::TownId;

    #[test]
    fn routes_are_connected_lanes_and_connectors_of_the_shortest_length() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        for (from, to) in [(0, 17), (5, 40), (3, 3), (12, 2)] {
            let r = plan(&town, from, 5.0, to, 20.0).unwrap();
            assert_eq!(r.pieces[0], On::Lane(from));
            assert_eq!(*r.pieces.last().unwrap(), On::Lane(to));
            for w in r.pieces.windows(2) {
                match (w[0], w[1]) {
                    (On::Lane(l), On::Connector(c)) => assert_eq!(town.connectors[c].from, l),
                    (On::Connector(c), On::Lane(l)) => assert_eq!(town.connectors[c].to, l),
                    other => panic!("not alternating: {other:?}"),
                }
            }
            assert!(r.length(&town) > 0.0);
        }
        assert!(plan(&town, 0, 0.0, 9999, 0.0).is_none());
    }

    #[test]
    fn boxes_overlap_when_they_touch_and_not_when_apart() {
        let a = Solid {
            centre: [0.0, 0.0],
            yaw: 0.0,
            half: [2.3, 1.08],
            z: [0.0, 1.5],
            class: crate::classes::Class::Vehicle,
            colour: [0, 0, 0],
            light: LightState::NotALight,
            glow: false,
        };
        assert!(overlap(&a, [4.5, 0.0], 0.0, [2.25, 0.95]));
        assert!(!overlap(&a, [4.6, 0.0], 0.0, [2.25, 0.95]));
        // Turned 45°, a corner reaches further.
        assert!(overlap(
            &a,
            [3.6, 0.0],
            std::f64::consts::FRAC_PI_4,
            [1.0, 1.0]
        ));
        assert!(!overlap(
            &a,
            [3.8, 0.0],
            std::f64::consts::FRAC_PI_4,
            [1.0, 1.0]
        ));
    }

    #[test]
    fn a_red_light_is_run_when_the_front_crosses_the_line_on_red_not_after() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let statics = buildings(&town);
        let lane = (0..town.lanes.len())
            .find(|&i| {
                town.nodes[town.lanes[i].to].kind == crate::town::NodeKind::Junction
                    && town.lanes[i].piece.length() > 40.0
            })
            .unwrap();
        let c = town.lanes[lane].next[0];
        let to = town.connectors[c].to;
        let len = town.lanes[lane].piece.length();
        let front = Car::LENGTH / 2.0;
        // A time when the lane's light is red for the next 2 s (the
        // lights' phases come from the episode's seed, 1 here).
        let lights = Episode::new(
            &town,
            plan(&town, lane, 1.0, lane, 2.0).unwrap(),
            0,
            0,
            1,
            &statics,
        )
        .traffic
        .lights;
        let red = (0..600)
            .map(|k| f64::from(k) * 0.1)
            .find(|&t| {
                (0..20).all(|j| lights.state(lane, t + f64::from(j) * 0.1) == Some(LightState::Red))
            })
            .unwrap();
        let go = Control {
            steer: 0.0,
            throttle: 0.5,
            brake: 0.0,
        };
        // (where the front starts from the line, m; red lights counted)
        for (front_to_line, runs) in [(1.0, 1), (-0.8, 0)] {
            let route = plan(&town, lane, len - front - front_to_line, to, 20.0).unwrap();
            let mut ep = Episode::new(&town, route, 0, 0, 1, &statics);
            ep.time = red;
            ep.ego.speed = 3.0;
            for _ in 0..15 {
                ep.step(&go, 0.1);
            }
            assert!(ep.progress > 0, "it drove into the junction");
            assert_eq!(ep.measurements.red_lights, runs, "from {front_to_line} m");
            // The line crossed is a light met; one already behind the front is not.
            assert_eq!(
                ep.measurements.lights_crossed, runs,
                "from {front_to_line} m"
            );
        }
    }

    #[test]
    fn leaving_the_road_at_full_lock_is_measured_off_road() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let statics = buildings(&town);
        let route = plan(&town, 0, 10.0, 0, 60.0).unwrap();
        let mut ep = Episode::new(&town, route, 0, 0, 1, &statics);
        // Full right lock at speed leaves the road.
        let c = Control {
            steer: 1.0,
            throttle: 0.8,
            brake: 0.0,
        };
        let mut left_road = false;
        for _ in 0..200 {
            ep.step(&c, 0.05);
            left_road |= ep.measurements.intersection_offroad > 0.5;
            if ep.measurements.collided() {
                break;
            }
        }
        assert!(left_road);
        assert_eq!(ep.measurements.collision_vehicles, 0.0);
    }
}
