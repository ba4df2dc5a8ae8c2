//! The town's agents: vehicles driving the lanes and pedestrians on the
//! sidewalks, under the traffic lights of [`crate::lights`].
//!
//! Owns [`Place`] (a position along a lane or a connector),
//! [`Vehicle`] and [`Pedestrian`], and [`Traffic`], which steps them all:
//!
//! - **vehicles** follow their lane and pick a connector at random at each
//!   junction; their speed follows the intelligent driver model (IDM) behind
//!   whatever is nearest ahead on their path: another vehicle or the ego
//!   car, a pedestrian in their lane, a stop line whose light is red (or
//!   yellow, when they can still stop), or the end of their lane while a
//!   vehicle is on a connector that crosses theirs (so junctions never hold
//!   two crossing paths, and queues form behind);
//! - **pedestrians** walk a road's sidewalk and turn back at a curve; at a
//!   junction they cross the arm on its zebra crossing and walk back on the
//!   other side, and now and then they cross mid-block; before stepping
//!   onto the road they wait while a vehicle is within 8 m or would reach
//!   them within 3 s.
//!   (CARLA's walkers cross without looking; ours look only that far, so
//!   that the ego car still meets pedestrians on the road.)
//!
//! Densities are NoCrash's, in its counts (our towns are CARLA's sizes
//! within 5 %): Town01 0 / 20 / 100 vehicles and 0 / 50 / 250
//! pedestrians, Town02 0 / 15 / 70 and 0 / 50 / 150 ([`Density`]).
//! [`Traffic::new`] allocates; [`Traffic::step`] allocates nothing, reads
//! no clock (time is its argument) and never panics.

use crate::classes::{Class, LightState};
use crate::draw::{Draw, stream};
use crate::lights::Lights;
use crate::render::Solid;
use crate::town::{
    CROSSING, LANE_HALF, NodeKind, Piece, ROAD_HALF, SIDEWALK_WIDTH, Town, TownId, VERGE, wrap,
};

/// NoCrash's traffic densities.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Density {
    /// No other vehicles or pedestrians.
    Empty,
    /// NoCrash's "regular".
    Regular,
    /// NoCrash's "dense".
    Dense,
}

impl Density {
    /// The three, in order.
    pub const ALL: [Density; 3] = [Density::Empty, Density::Regular, Density::Dense];

    /// Its name: `empty`, `regular`, `dense`.
    pub const fn name(self) -> &'static str {
        match self {
            Density::Empty => "empty",
            Density::Regular => "regular",
            Density::Dense => "dense",
        }
    }

    /// The density of a name.
    pub fn parse(s: &str) -> Option<Density> {
        Density::ALL
            .into_iter()
            .find(|d| d.name().eq_ignore_ascii_case(s))
    }

    /// How many vehicles and pedestrians, NoCrash's numbers for the town.
    pub const fn counts(self, town: TownId) -> (usize, usize) {
        match (town, self) {
            (_, Density::Empty) => (0, 0),
            (TownId::Town01, Density::Regular) => (20, 50),
            (TownId::Town01, Density::Dense) => (100, 250),
            (TownId::Town02, Density::Regular) => (15, 50),
            (TownId::Town02, Density::Dense) => (70, 150),
        }
    }
}

/// Where something is on the lane graph.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Place {
    /// On a lane (`Lane(i)`) or a connector (`Connector(i)`).
    pub on: On,
    /// How far along it, m.
    pub s: f64,
}

/// A lane or a connector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum On {
    /// Lane `i` of the town.
    Lane(usize),
    /// Connector `i` of the town.
    Connector(usize),
}

/// The piece of `on` in `town`.
pub fn piece(town: &Town, on: On) -> &Piece {
    match on {
        On::Lane(i) => &town.lanes[i].piece,
        On::Connector(i) => &town.connectors[i].piece,
    }
}

/// Where a point with a heading lies on the lane graph: the lane or
/// connector whose centre line is nearest (within 3 m, heading within
/// 60°), and the lateral offset from it (m, left positive).
pub fn locate(town: &Town, p: [f64; 2], heading: f64) -> Option<(Place, f64)> {
    let mut best: Option<(Place, f64)> = None;
    let ons = (0..town.lanes.len())
        .map(On::Lane)
        .chain((0..town.connectors.len()).map(On::Connector));
    for on in ons {
        let pc = piece(town, on);
        let (s, lat) = pc.project(p);
        if lat.abs() > 3.0 {
            continue;
        }
        let (q, h) = pc.at(s);
        let off = (q[0] - p[0]).hypot(q[1] - p[1]);
        if off > lat.abs() + 0.5 || wrap(h - heading).abs() > 60f64.to_radians() {
            continue;
        }
        if best.is_none_or(|(_, b)| lat.abs() < b.abs()) {
            best = Some((Place { on, s }, lat));
        }
    }
    best
}

/// The ego car as the traffic sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ego {
    /// Its place on the lane graph, if it is on it.
    pub place: Option<Place>,
    /// The connector its route takes at the end of its lane.
    pub next: Option<usize>,
    /// Its position, m.
    pub at: [f64; 2],
    /// Its heading, rad.
    pub yaw: f64,
    /// Its speed, m/s.
    pub speed: f64,
}

impl Ego {
    /// No ego car (far away, still).
    pub const NONE: Ego = Ego {
        place: None,
        next: None,
        at: [-1.0e6, -1.0e6],
        yaw: 0.0,
        speed: 0.0,
    };
}

/// Another vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vehicle {
    /// Where it is.
    pub place: Place,
    /// The connector it takes at the end of its lane.
    pub next: usize,
    /// Speed, m/s.
    pub speed: f64,
    /// The speed it wants, m/s.
    pub desired: f64,
    /// Its colour.
    pub colour: [u8; 3],
}

/// Vehicles' size (all alike), m.
pub const VEHICLE_SIZE: [f64; 3] = [4.5, 1.9, 1.5];

/// A pedestrian.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pedestrian {
    /// Position, m.
    pub at: [f64; 2],
    /// Walking direction, rad.
    pub heading: f64,
    /// Walking speed, m/s.
    pub speed: f64,
    /// The road whose sidewalk it walks, which side (+1 left of the road's
    /// direction, −1 right) and which way along it (+1 toward `b`).
    pub road: usize,
    /// Side of the road, ±1.
    pub side: f64,
    /// Direction along the road, ±1.
    pub dir: f64,
    /// Crossing the road: the lateral offset it walks to.
    pub crossing_to: Option<f64>,
    /// Its colour.
    pub colour: [u8; 3],
}

/// Pedestrians' size, m.
pub const PEDESTRIAN_SIZE: [f64; 3] = [0.5, 0.5, 1.8];

/// All the agents of an episode.
#[derive(Debug, Clone)]
pub struct Traffic {
    /// The lights.
    pub lights: Lights,
    /// The vehicles.
    pub vehicles: Vec<Vehicle>,
    /// The pedestrians.
    pub pedestrians: Vec<Pedestrian>,
    /// Per connector, the connectors at its node whose paths cross it.
    conflicts: Vec<Vec<usize>>,
    /// The agents as drawn.
    solids: Vec<Solid>,
    draw: Draw,
}

/// The intelligent driver model's constants: comfortable acceleration and
/// braking (m/s²), standstill gap (m), time headway (s).
const IDM: (f64, f64, f64, f64) = (2.0, 3.0, 2.5, 1.2);
/// How far to either side of a vehicle's path another vehicle's centre
/// blocks it, m.
const VEHICLE_REACH: f64 = 1.6;
/// A vehicle this near its stop line, and not stopping, has the
/// connector after it: others whose paths cross wait, m.
const COMMITTED: f64 = 8.0;
/// A lane whose first this many metres hold a stopped vehicle is queued
/// back to its junction, m.
const QUEUE_CLEAR: f64 = VEHICLE_SIZE[0] + 3.0;
/// How far ahead vehicles look, m.
const LOOKAHEAD: f64 = 60.0;

impl Traffic {
    /// The agents of an episode: `vehicles` and `pedestrians` placed by
    /// draws from `seed`, away from `keep_clear` (the ego car's start) by
    /// 15 m.
    pub fn new(
        town: &Town,
        vehicles: usize,
        pedestrians: usize,
        seed: u64,
        keep_clear: [f64; 2],
    ) -> Traffic {
        let conflicts = conflicts(town);
        let mut vd = Draw::new(seed, stream::VEHICLES);
        let mut placed: Vec<Vehicle> = Vec::with_capacity(vehicles);
        let mut tries = 0;
        while placed.len() < vehicles && tries < 100 * vehicles.max(1) {
            tries += 1;
            let lane = vd.below(town.lanes.len());
            let l = &town.lanes[lane];
            let s = vd.uniform(0.0, l.piece.length());
            let (p, _) = l.piece.at(s);
            let clear = (p[0] - keep_clear[0]).hypot(p[1] - keep_clear[1]) > 15.0
                && placed.iter().all(|v| {
                    let (q, _) = piece(town, v.place.on).at(v.place.s);
                    (p[0] - q[0]).hypot(p[1] - q[1]) > 10.0
                });
            if !clear || l.next.is_empty() {
                continue;
            }
            let next = l.next[vd.below(l.next.len())];
            placed.push(Vehicle {
                place: Place {
                    on: On::Lane(lane),
                    s,
                },
                next,
                speed: 0.0,
                desired: vd.uniform(6.5, 8.9),
                colour: VEHICLE_COLOURS[vd.below(VEHICLE_COLOURS.len())],
            });
        }
        let mut pd = Draw::new(seed, stream::PEDESTRIANS);
        let mut walkers = Vec::with_capacity(pedestrians);
        for _ in 0..pedestrians {
            let road = pd.below(town.roads.len());
            let r = &town.roads[road];
            let side = if pd.chance(0.5) { 1.0 } else { -1.0 };
            // On the straight, clear of the bends at curves.
            let clear = |n: usize| match town.nodes[n].kind {
                NodeKind::Junction => VERGE,
                NodeKind::Curve => crate::town::CURVE_RADIUS,
            };
            let u = pd.uniform(clear(r.a), r.length - clear(r.b));
            let dir = if pd.chance(0.5) { 1.0 } else { -1.0 };
            let at = road_point(town, road, u, side * WALK_OFFSET);
            walkers.push(Pedestrian {
                at,
                heading: heading_of(town, road, dir),
                speed: pd.uniform(1.0, 1.6),
                road,
                side,
                dir,
                crossing_to: None,
                colour: PEDESTRIAN_COLOURS[pd.below(PEDESTRIAN_COLOURS.len())],
            });
        }
        let solids = Vec::with_capacity(placed.len() * 2 + walkers.len());
        let mut t = Traffic {
            lights: Lights::new(town, seed),
            vehicles: placed,
            pedestrians: walkers,
            conflicts,
            solids,
            draw: pd,
        };
        t.refresh_solids(town);
        t
    }

    /// Advance every agent by `dt` to time `t` (s), with the ego car as an
    /// obstacle for all.
    pub fn step(&mut self, town: &Town, t: f64, dt: f64, ego: &Ego) {
        let (ego_at, ego_speed) = (ego.at, ego.speed);
        self.lights.update(t);
        // Vehicles, one after another in index order: each sees those
        // before it where they have just moved to, which settles who goes
        // first at a junction.
        for k in 0..self.vehicles.len() {
            let v = self.vehicles[k];
            let gap = self.gap_ahead(town, k, t, ego);
            let (a_max, b, s0, headway) = IDM;
            let mut acc = a_max * (1.0 - (v.speed / v.desired).powi(4));
            if let Some((gap, lead_speed)) = gap {
                let dv = v.speed - lead_speed;
                let want =
                    s0 + (v.speed * headway + v.speed * dv / (2.0 * (a_max * b).sqrt())).max(0.0);
                acc -= a_max * (want / gap.max(0.1)).powi(2);
            }
            let acc = acc.clamp(-8.0, a_max);
            let vehicle = &mut self.vehicles[k];
            let speed = (vehicle.speed + acc * dt).max(0.0);
            let ds = (vehicle.speed + speed) / 2.0 * dt;
            vehicle.speed = speed;
            advance(town, vehicle, ds, &mut self.draw);
        }
        // Pedestrians.
        for k in 0..self.pedestrians.len() {
            let p = self.pedestrians[k];
            let road = &town.roads[p.road];
            let u = {
                let a = town.nodes[road.a].at;
                (p.at[0] - a[0]) * road.dir[0] + (p.at[1] - a[1]) * road.dir[1]
            };
            let step = p.speed * dt;
            if let Some(to) = p.crossing_to {
                // Walk across toward `to`; never into a car's footprint:
                // blocked, walk back to the side it came from (blocked
                // both ways, wait).
                let w = lateral(town, p.road, p.at);
                let dw = (to - w).clamp(-step, step);
                let next = road_point(town, p.road, u, w + dw);
                if self.occupied(town, next, ego) {
                    let back = p.side * WALK_OFFSET;
                    if (back - to).abs() > 1e-9 {
                        self.pedestrians[k].crossing_to = Some(back);
                    }
                    continue;
                }
                let ped = &mut self.pedestrians[k];
                ped.at = next;
                ped.heading = heading_of(town, ped.road, 0.0)
                    + if to > w {
                        std::f64::consts::FRAC_PI_2
                    } else {
                        -std::f64::consts::FRAC_PI_2
                    };
                if (to - w).abs() <= step {
                    ped.crossing_to = None;
                    ped.side = to.signum();
                    ped.dir = -ped.dir;
                    ped.heading = heading_of(town, ped.road, ped.dir);
                }
                continue;
            }
            let ped = &mut self.pedestrians[k];
            let u_next = u + ped.dir * step;
            let (ta, tb) = (town.nodes[road.a].kind, town.nodes[road.b].kind);
            let near_end = |node_kind: NodeKind, dist: f64| match node_kind {
                NodeKind::Junction => dist <= (CROSSING.0 + CROSSING.1) / 2.0,
                NodeKind::Curve => dist <= crate::town::CURVE_RADIUS,
            };
            let end = if ped.dir > 0.0 {
                near_end(tb, road.length - u_next).then_some(tb)
            } else {
                near_end(ta, u_next).then_some(ta)
            };
            let mid_block =
                self.draw.chance(dt / 60.0) && u > 2.0 * VERGE && u < road.length - 2.0 * VERGE;
            match end {
                Some(NodeKind::Junction) | None if end.is_some() || mid_block => {
                    // Cross when no vehicle would reach the crossing within 3 s.
                    let at = ped.at;
                    let busy = self.vehicles.iter().any(|v| {
                        let (q, _) = piece(town, v.place.on).at(v.place.s);
                        (q[0] - at[0]).hypot(q[1] - at[1]) < 8.0 + 3.0 * v.speed
                    }) || (ego_at[0] - at[0]).hypot(ego_at[1] - at[1])
                        < 8.0 + 3.0 * ego_speed;
                    if !busy {
                        ped.crossing_to = Some(-ped.side * WALK_OFFSET);
                    }
                }
                Some(_) => {
                    ped.dir = -ped.dir;
                    ped.heading = heading_of(town, ped.road, ped.dir);
                }
                None => {
                    ped.at = road_point(town, ped.road, u_next, ped.side * WALK_OFFSET);
                }
            }
        }
        self.refresh_solids(town);
    }

    /// Whether a pedestrian at `q` would be inside a car: the ego car's or
    /// a vehicle's footprint, grown by the pedestrian's half width and
    /// [`STANDOFF`].
    fn occupied(&self, town: &Town, q: [f64; 2], ego: &Ego) -> bool {
        let m = PEDESTRIAN_SIZE[0] / 2.0 + STANDOFF;
        let inside = |c: [f64; 2], h: f64, half: [f64; 2]| {
            let (dx, dy) = (q[0] - c[0], q[1] - c[1]);
            let (s, co) = h.sin_cos();
            let along = dx * co + dy * s;
            let across = -dx * s + dy * co;
            along.abs() < half[0] + m && across.abs() < half[1] + m
        };
        let car = [
            crate::vehicle::Car::LENGTH / 2.0,
            crate::vehicle::Car::WIDTH / 2.0,
        ];
        inside(ego.at, ego.yaw, car)
            || self.vehicles.iter().any(|v| {
                let (c, h) = piece(town, v.place.on).at(v.place.s);
                inside(c, h, [VEHICLE_SIZE[0] / 2.0, VEHICLE_SIZE[1] / 2.0])
            })
    }

    /// The gap to what is nearest ahead of vehicle `k` on its path, and
    /// that thing's speed.
    fn gap_ahead(&self, town: &Town, k: usize, t: f64, ego: &Ego) -> Option<(f64, f64)> {
        let me = &self.vehicles[k];
        // The path ahead: the rest of this piece, then (from a lane) the
        // chosen connector and the lane after it, or (from a connector)
        // the lane it joins.
        let mut path: [(On, f64); 3] = [(me.place.on, 0.0); 3];
        let here = piece(town, me.place.on).length() - me.place.s;
        let n = match me.place.on {
            On::Lane(_) => {
                path[1] = (On::Connector(me.next), here);
                let c = &town.connectors[me.next];
                path[2] = (On::Lane(c.to), here + c.piece.length());
                3
            }
            On::Connector(c) => {
                path[1] = (On::Lane(town.connectors[c].to), here);
                2
            }
        };
        // Where a point lies on the path ahead (distance from this vehicle,
        // offset from the path), if it lies on it at all: by geometry, so
        // that a vehicle on another connector out of the same lane (they
        // overlap where they start), or the ego car wherever it is, counts.
        let on_path = |q: [f64; 2], reach: f64| -> Option<f64> {
            let mut best: Option<f64> = None;
            for &(p, offset) in &path[..n] {
                let pc = piece(town, p);
                let (s, lat) = pc.project(q);
                if lat.abs() < reach && s > 0.0 && s < pc.length() {
                    let d = if p == me.place.on {
                        s - me.place.s
                    } else {
                        offset + s
                    };
                    if d > 0.0 && best.is_none_or(|b| d < b) {
                        best = Some(d);
                    }
                }
            }
            best
        };
        let mut best: Option<(f64, f64)> = None;
        let mut consider = |gap: f64, speed: f64| {
            if gap < LOOKAHEAD && best.is_none_or(|(g, _)| gap < g) {
                best = Some((gap, speed));
            }
        };
        let (me_at, _) = piece(town, me.place.on).at(me.place.s);
        for (j, other) in self.vehicles.iter().enumerate() {
            if j == k {
                continue;
            }
            let (q, _) = piece(town, other.place.on).at(other.place.s);
            if (q[0] - me_at[0]).abs() > LOOKAHEAD + 10.0
                || (q[1] - me_at[1]).abs() > LOOKAHEAD + 10.0
            {
                continue;
            }
            if let Some(d) = on_path(q, VEHICLE_REACH) {
                consider(d - VEHICLE_SIZE[0], other.speed);
            }
        }
        if let Some(d) = on_path(ego.at, VEHICLE_REACH) {
            consider(
                d - (VEHICLE_SIZE[0] + crate::vehicle::Car::LENGTH) / 2.0,
                ego.speed,
            );
        }
        if let On::Lane(lane) = me.place.on {
            // The stop line: red, or yellow while it can still stop.
            let stop_gap = here - 1.0;
            let must_stop = match self.lights.state(lane, t) {
                Some(LightState::Red) => true,
                Some(LightState::Yellow) => stop_gap > me.speed * me.speed / (2.0 * IDM.1),
                _ => false,
            };
            let taken = self.junction_taken(town, me.next, here, Some(k), Some(ego));
            if (must_stop || taken) && stop_gap > -1.0 {
                consider(stop_gap.max(0.0), 0.0);
            }
        }
        // Pedestrians on the road in its lane ahead.
        for p in &self.pedestrians {
            if p.crossing_to.is_some()
                && let Some(d) = on_path(p.at, LANE_HALF + 0.8)
            {
                consider(d - VEHICLE_SIZE[0] / 2.0 - 1.0, 0.0);
            }
        }
        best
    }

    /// Whether a vehicle `distance` metres from the end of its lane must
    /// wait at its line before taking `connector`: another vehicle (or the
    /// ego car, when `ego` is given) is on a connector whose path crosses
    /// it, or is committed to one: on a lane into it, moving faster than 2
    /// m/s, within [`COMMITTED`] of its line and nearer its line than the
    /// asker is to its own (the nearer goes first). `skip` is the asker's
    /// own index among the vehicles.
    pub fn junction_taken(
        &self,
        town: &Town,
        connector: usize,
        distance: f64,
        skip: Option<usize>,
        ego: Option<&Ego>,
    ) -> bool {
        let Some(crossing) = self.conflicts.get(connector) else {
            return false;
        };
        let holds = |on: On, s: f64, next: Option<usize>, speed: f64| match on {
            On::Connector(c) => crossing.contains(&c),
            On::Lane(l) => {
                let left = town.lanes[l].piece.length() - s;
                next.is_some_and(|n| crossing.contains(&n))
                    && speed > 2.0
                    && left < COMMITTED
                    && left < distance
            }
        };
        // The box is kept clear: no one enters while the lane it leads to
        // is queued back to its start.
        let out = town.connectors[connector].to;
        let queued =
            |on: On, s: f64, speed: f64| on == On::Lane(out) && s < QUEUE_CLEAR && speed < 1.0;
        self.vehicles.iter().enumerate().any(|(j, v)| {
            Some(j) != skip
                && (holds(v.place.on, v.place.s, Some(v.next), v.speed)
                    || queued(v.place.on, v.place.s, v.speed))
        }) || ego.is_some_and(|e| {
            e.place
                .is_some_and(|p| holds(p.on, p.s, e.next, e.speed) || queued(p.on, p.s, e.speed))
        })
    }

    fn refresh_solids(&mut self, town: &Town) {
        self.solids.clear();
        for v in &self.vehicles {
            let (p, h) = piece(town, v.place.on).at(v.place.s);
            self.solids.push(Solid {
                centre: p,
                yaw: h,
                half: [VEHICLE_SIZE[0] / 2.0, VEHICLE_SIZE[1] / 2.0],
                z: [0.25, 1.05],
                class: Class::Vehicle,
                colour: v.colour,
                light: LightState::NotALight,
                glow: false,
            });
            self.solids.push(Solid {
                centre: [p[0] - 0.3 * h.cos(), p[1] - 0.3 * h.sin()],
                yaw: h,
                half: [1.2, 0.8],
                z: [1.05, VEHICLE_SIZE[2]],
                class: Class::Vehicle,
                colour: [60, 70, 80],
                light: LightState::NotALight,
                glow: false,
            });
        }
        for p in &self.pedestrians {
            self.solids.push(Solid {
                centre: p.at,
                yaw: p.heading,
                half: [PEDESTRIAN_SIZE[0] / 2.0, PEDESTRIAN_SIZE[1] / 2.0],
                z: [0.0, PEDESTRIAN_SIZE[2]],
                class: Class::Pedestrian,
                colour: p.colour,
                light: LightState::NotALight,
                glow: false,
            });
        }
    }

    /// The vehicles and pedestrians as drawn.
    pub fn solids(&self) -> &[Solid] {
        &self.solids
    }
}

/// How far from a car's side a crossing pedestrian stays, m.
pub const STANDOFF: f64 = 0.3;

/// Pedestrians walk this far from the road's centre line, m.
const WALK_OFFSET: f64 = ROAD_HALF + SIDEWALK_WIDTH / 2.0 + 0.3;

const VEHICLE_COLOURS: [[u8; 3]; 6] = [
    [180, 30, 30],
    [30, 60, 160],
    [220, 220, 220],
    [30, 30, 30],
    [200, 160, 40],
    [70, 120, 70],
];

const PEDESTRIAN_COLOURS: [[u8; 3]; 5] = [
    [60, 60, 120],
    [140, 50, 50],
    [50, 50, 50],
    [170, 150, 110],
    [40, 100, 90],
];

/// The point `u` along road `road` and `w` to the left of its centre line.
fn road_point(town: &Town, road: usize, u: f64, w: f64) -> [f64; 2] {
    let r = &town.roads[road];
    let a = town.nodes[r.a].at;
    [
        a[0] + r.dir[0] * u - r.dir[1] * w,
        a[1] + r.dir[1] * u + r.dir[0] * w,
    ]
}

/// How far left of road `road`'s centre line a point is.
fn lateral(town: &Town, road: usize, p: [f64; 2]) -> f64 {
    let r = &town.roads[road];
    let a = town.nodes[r.a].at;
    r.dir[0] * (p[1] - a[1]) - r.dir[1] * (p[0] - a[0])
}

/// The heading along road `road` in direction `dir` (+1 toward `b`; 0
/// gives the road's own direction).
fn heading_of(town: &Town, road: usize, dir: f64) -> f64 {
    let r = &town.roads[road];
    let h = r.dir[1].atan2(r.dir[0]);
    if dir < 0.0 {
        h + std::f64::consts::PI
    } else {
        h
    }
}

/// Move a vehicle `ds` metres along its path, choosing its next connector
/// as it enters a lane.
fn advance(town: &Town, v: &mut Vehicle, mut ds: f64, draw: &mut Draw) {
    for _ in 0..4 {
        let len = piece(town, v.place.on).length();
        if v.place.s + ds <= len {
            v.place.s += ds;
            return;
        }
        ds -= len - v.place.s;
        match v.place.on {
            On::Lane(_) => {
                v.place = Place {
                    on: On::Connector(v.next),
                    s: 0.0,
                };
            }
            On::Connector(c) => {
                let lane = town.connectors[c].to;
                let next = &town.lanes[lane].next;
                if !next.is_empty() {
                    v.next = next[draw.below(next.len())];
                }
                v.place = Place {
                    on: On::Lane(lane),
                    s: 0.0,
                };
            }
        }
    }
}

/// For each connector, the other connectors at its node whose centre
/// lines pass within 2.5 m of its own (paths that cross or merge), not
/// counting those leaving the same lane.
fn conflicts(town: &Town) -> Vec<Vec<usize>> {
    let samples = |p: &Piece| -> Vec<[f64; 2]> {
        let l = p.length();
        (0..=20).map(|k| p.at(l * k as f64 / 20.0).0).collect()
    };
    let pts: Vec<Vec<[f64; 2]>> = town.connectors.iter().map(|c| samples(&c.piece)).collect();
    let mut out = vec![Vec::new(); town.connectors.len()];
    for (i, ci) in town.connectors.iter().enumerate() {
        for (j, cj) in town.connectors.iter().enumerate() {
            if i == j || ci.node != cj.node || ci.from == cj.from {
                continue;
            }
            let close = pts[i].iter().any(|p| {
                pts[j]
                    .iter()
                    .any(|q| (p[0] - q[0]).hypot(p[1] - q[1]) < 2.5)
            });
            if close {
                out[i].push(j);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn town() -> Town {
        Town::build(TownId::Town01, 1).unwrap()
    }

    fn run(
        town: &Town,
        vehicles: usize,
        pedestrians: usize,
        seconds: f64,
    ) -> (Traffic, usize, usize) {
        let mut tr = Traffic::new(town, vehicles, pedestrians, 9, [-1000.0, -1000.0]);
        let dt = 0.1;
        let mut red_runs = 0;
        let mut overlaps = 0;
        for k in 0..(seconds / dt) as usize {
            let time = k as f64 * dt;
            let before: Vec<Place> = tr.vehicles.iter().map(|v| v.place).collect();
            tr.step(town, time + dt, dt, &Ego::NONE);
            for (v, b) in tr.vehicles.iter().zip(&before) {
                // Left a lane onto a connector: the light was not red.
                if let (On::Lane(l), On::Connector(_)) = (b.on, v.place.on)
                    && tr.lights.state(l, time + dt) == Some(LightState::Red)
                    && tr.lights.state(l, time) == Some(LightState::Red)
                {
                    red_runs += 1;
                }
            }
            let boxes: Vec<([f64; 2], f64)> = tr
                .vehicles
                .iter()
                .map(|v| {
                    let (p, h) = piece(town, v.place.on).at(v.place.s);
                    (p, h)
                })
                .collect();
            for i in 0..boxes.len() {
                for j in i + 1..boxes.len() {
                    let d = (boxes[i].0[0] - boxes[j].0[0]).hypot(boxes[i].0[1] - boxes[j].0[1]);
                    if d < VEHICLE_SIZE[1] {
                        overlaps += 1;
                    }
                }
            }
        }
        (tr, red_runs, overlaps)
    }

    #[test]
    fn dense_traffic_drives_without_crossing_reds_or_running_into_each_other() {
        let t = town();
        let (tr, red_runs, overlaps) = run(&t, 100, 0, 120.0);
        assert_eq!(tr.vehicles.len(), 100);
        assert_eq!(red_runs, 0, "vehicles entered junctions on red");
        assert_eq!(overlaps, 0, "vehicles overlapped");
        let moving = tr.vehicles.iter().filter(|v| v.speed > 1.0).count();
        let mean = tr.vehicles.iter().map(|v| v.speed).sum::<f64>() / 100.0;
        assert!(
            moving > 20 && mean > 2.0,
            "traffic flows: {moving} moving, mean {mean} m/s"
        );
    }

    #[test]
    fn pedestrians_keep_to_sidewalks_except_when_crossing_and_do_cross() {
        let t = town();
        let mut tr = Traffic::new(&t, 0, 250, 5, [-1000.0, -1000.0]);
        let mut crossed = 0;
        for k in 0..1200 {
            let was: Vec<bool> = tr
                .pedestrians
                .iter()
                .map(|p| p.crossing_to.is_some())
                .collect();
            tr.step(&t, k as f64 * 0.1, 0.1, &Ego::NONE);
            for (p, w) in tr.pedestrians.iter().zip(&was) {
                let on = t.map.at(p.at[0], p.at[1]);
                if p.crossing_to.is_none() && !w {
                    assert!(
                        matches!(
                            on,
                            crate::map::Surface::Pavement | crate::map::Surface::Kerb
                        ),
                        "{p:?} walks on {on:?}"
                    );
                }
                crossed += usize::from(*w && p.crossing_to.is_none());
            }
        }
        assert!(crossed > 20, "{crossed} crossings in 2 minutes");
    }

    #[test]
    fn a_crossing_pedestrian_never_walks_into_a_standing_car_and_turns_back() {
        let t = town();
        let mut tr = Traffic::new(&t, 0, 250, 5, [-1000.0, -1000.0]);
        let mut ego = Ego::NONE;
        let mut blocked = None;
        let mut turned = false;
        let (half_l, half_w) = (
            crate::vehicle::Car::LENGTH / 2.0,
            crate::vehicle::Car::WIDTH / 2.0,
        );
        for k in 0..1200 {
            tr.step(&t, k as f64 * 0.1, 0.1, &ego);
            if blocked.is_none()
                && let Some((i, p)) = tr
                    .pedestrians
                    .iter()
                    .enumerate()
                    .find(|(_, p)| p.crossing_to.is_some())
            {
                // A car stands across its path, mid-road, along the road.
                let road = &t.roads[p.road];
                let a = t.nodes[road.a].at;
                let u = (p.at[0] - a[0]) * road.dir[0] + (p.at[1] - a[1]) * road.dir[1];
                ego = Ego {
                    at: road_point(&t, p.road, u, 0.0),
                    yaw: road.dir[1].atan2(road.dir[0]),
                    ..Ego::NONE
                };
                blocked = Some((i, p.crossing_to));
            }
            if let Some((i, Some(to))) = blocked
                && tr.pedestrians[i].crossing_to == Some(-to)
            {
                turned = true;
            }
            for p in &tr.pedestrians {
                let (dx, dy) = (p.at[0] - ego.at[0], p.at[1] - ego.at[1]);
                let (s, c) = ego.yaw.sin_cos();
                let inside = (dx * c + dy * s).abs() < half_l && (-dx * s + dy * c).abs() < half_w;
                assert!(!inside, "step {k}: {p:?} inside the car at {:?}", ego.at);
            }
        }
        assert!(blocked.is_some(), "somebody crossed");
        assert!(turned, "the pedestrian the car blocked walked back");
    }

    #[test]
    fn one_seed_gives_one_traffic() {
        let t = Town::build(TownId::Town02, 1).unwrap();
        let a = run(&t, 15, 50, 20.0).0;
        let b = run(&t, 15, 50, 20.0).0;
        assert_eq!(a.vehicles, b.vehicles);
        assert_eq!(a.pedestrians, b.pedestrians);
        assert_eq!(Density::Dense.counts(TownId::Town02), (70, 150));
        assert_eq!(Density::parse("Regular"), Some(Density::Regular));
    }
}
