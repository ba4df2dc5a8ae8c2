//! Towns: a road graph on a lattice, its ground painted into a
//! [`GroundMap`], the lanes and junction connectors that cars drive on, and
//! the buildings beside the roads.
//!
//! Owns [`TownId`] (the two towns: `Town01`, where the model trains, and
//! `Town02`, the new town of NoCrash's generalisation conditions, of another
//! layout, size and look), [`Town`] (built once at start from the town's
//! table: its [`Node`]s, [`Road`]s, [`Lane`]s, [`Connector`]s,
//! [`Building`]s and ground map) and [`Piece`], the geometry of a lane or a
//! connector (a segment or a quarter circle) with its length, points and
//! the projection of a point onto it.
//!
//! The layout (our choice; CARLA's towns are hand-modelled and cannot be
//! copied): roads are straight and axis-aligned between nodes of a lattice,
//! one 4 m lane each way (right-hand traffic and CARLA's lane width, about
//! 4 m in Town01 and Town02), 3 m sidewalks with a 0.3 m kerb. A node where two roads meet at a right angle is a
//! **curve** (a quarter circle of 14 m radius on the centre line); a node of
//! three or four roads is a **T** or **4-way junction**: a square of road
//! with kerb corners rounded to 3 m, a zebra crossing on each arm (4.5 to
//! 6.5 m from the centre), a stop
//! line across the incoming lane, where the lane ends (7.5 m from the
//! centre), and connectors through it: straight lines, right turns of
//! radius 5.5 m and left turns of 9.5 m. The centre line is dashed (3 m of paint, 3 m of
//! gap) and has no paint inside junctions. Grass is everywhere else, and
//! buildings stand on it beside the sidewalks, drawn from the town's seed.
//! Everything is built at start (it allocates); nothing here runs on a
//! tick except [`Piece`]'s pure geometry. Never panics: a town table that
//! breaks a rule (a node of one road, a bend that is not a right angle, a
//! diagonal or too short road, roads that cross without a node) is a
//! [`TownError`] naming it.

use std::f64::consts::FRAC_PI_2;

use crate::draw::{Draw, stream};
use crate::map::{GroundMap, Surface};

/// Width of a lane, m.
pub const LANE_WIDTH: f64 = 4.0;
/// Half a lane's width, m.
pub const LANE_HALF: f64 = LANE_WIDTH / 2.0;
/// From the centre line to the kerb (two lanes), m.
pub const ROAD_HALF: f64 = LANE_WIDTH;
/// The kerb's width, m (part of the sidewalk).
pub const KERB_WIDTH: f64 = 0.3;
/// The sidewalk's width, kerb included, m.
pub const SIDEWALK_WIDTH: f64 = 3.0;
/// From the centre line to the sidewalk's outer edge, m.
pub const VERGE: f64 = ROAD_HALF + SIDEWALK_WIDTH;
/// Where lanes end at a junction (the stop line), from its centre, m.
pub const JUNCTION_TRIM: f64 = 7.5;
/// The radius of a junction's kerb corners, m.
pub const CORNER_KERB: f64 = VERGE - ROAD_HALF;
/// A curve's centre-line radius, m.
pub const CURVE_RADIUS: f64 = 14.0;
/// Half the width of painted lines, m.
pub const LINE_HALF: f64 = 0.1;
/// Length of a dash of the centre line, and of the gap after it, m.
pub const DASH: f64 = 3.0;
/// Depth of a stop line, m.
pub const STOP_LINE: f64 = 0.4;
/// Zebra crossings span this range of distances from a junction's centre, m.
pub const CROSSING: (f64, f64) = (ROAD_HALF + 0.5, VERGE - 0.5);
/// Side of a ground-map cell, m.
pub const CELL: f64 = 0.1;
/// Grass around the road net, m.
const MARGIN: f64 = 40.0;

/// The towns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TownId {
    /// The training town: 396 × 324 m, 4-way and T junctions, four curves.
    Town01,
    /// The new town: 190 × 200 m, T junctions only, four curves, taller and
    /// denser buildings in other colours.
    Town02,
}

impl TownId {
    /// Both towns.
    pub const ALL: [TownId; 2] = [TownId::Town01, TownId::Town02];

    /// Its name, as CARLA spells its towns.
    pub const fn name(self) -> &'static str {
        match self {
            TownId::Town01 => "Town01",
            TownId::Town02 => "Town02",
        }
    }

    /// The town of a name (`Town01`, `Town02`; case-insensitive).
    pub fn parse(name: &str) -> Option<TownId> {
        TownId::ALL
            .into_iter()
            .find(|t| t.name().eq_ignore_ascii_case(name))
    }

    fn table(self) -> Table {
        match self {
            TownId::Town01 => Table {
                xs: &[0.0, 96.0, 192.0, 300.0, 396.0],
                ys: &[0.0, 108.0, 204.0, 324.0],
                roads: &[
                    // The ring.
                    ((0, 0), (2, 0)),
                    ((2, 0), (3, 0)),
                    ((3, 0), (4, 0)),
                    ((4, 0), (4, 1)),
                    ((4, 1), (4, 2)),
                    ((4, 2), (4, 3)),
                    ((2, 3), (4, 3)),
                    ((1, 3), (2, 3)),
                    ((0, 3), (1, 3)),
                    ((0, 1), (0, 3)),
                    ((0, 0), (0, 1)),
                    // Inside it.
                    ((0, 1), (1, 1)),
                    ((1, 1), (2, 1)),
                    ((2, 1), (3, 1)),
                    ((3, 1), (4, 1)),
                    ((2, 0), (2, 1)),
                    ((2, 1), (2, 2)),
                    ((2, 2), (2, 3)),
                    ((1, 1), (1, 3)),
                    ((3, 0), (3, 1)),
                    ((2, 2), (4, 2)),
                ],
                buildings: BuildingStyle {
                    setback: (1.0, 4.0),
                    width: (10.0, 24.0),
                    depth: (8.0, 16.0),
                    height: (5.0, 16.0),
                    gap: (1.0, 8.0),
                },
            },
            TownId::Town02 => Table {
                xs: &[0.0, 80.0, 190.0],
                ys: &[0.0, 70.0, 135.0, 200.0],
                roads: &[
                    ((0, 0), (1, 0)),
                    ((1, 0), (2, 0)),
                    ((2, 0), (2, 2)),
                    ((2, 2), (2, 3)),
                    ((1, 3), (2, 3)),
                    ((0, 3), (1, 3)),
                    ((0, 1), (0, 3)),
                    ((0, 0), (0, 1)),
                    ((1, 0), (1, 1)),
                    ((1, 1), (1, 2)),
                    ((0, 1), (1, 1)),
                    ((1, 2), (2, 2)),
                    ((1, 2), (1, 3)),
                ],
                buildings: BuildingStyle {
                    setback: (0.5, 2.0),
                    width: (8.0, 18.0),
                    depth: (8.0, 14.0),
                    height: (9.0, 28.0),
                    gap: (0.5, 3.0),
                },
            },
        }
    }
}

/// A lattice point: column and row.
type Lattice = (usize, usize);

/// A town's table: the lattice lines and the roads between lattice points.
struct Table {
    xs: &'static [f64],
    ys: &'static [f64],
    roads: &'static [(Lattice, Lattice)],
    buildings: BuildingStyle,
}

/// The ranges a town's buildings are drawn from, m.
#[derive(Debug, Clone, Copy)]
struct BuildingStyle {
    setback: (f64, f64),
    width: (f64, f64),
    depth: (f64, f64),
    height: (f64, f64),
    gap: (f64, f64),
}

/// A town table that breaks a rule of the layout.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{town}: {what}")]
pub struct TownError {
    /// The town.
    pub town: &'static str,
    /// What is wrong, naming the node or road.
    pub what: String,
}

/// What a node is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NodeKind {
    /// Two roads at a right angle: the road bends.
    Curve,
    /// Three (T) or four (4-way) roads: a junction with stop lines.
    Junction,
}

/// A node of the road graph.
#[derive(Debug, Clone, PartialEq)]
pub struct Node {
    /// Its position, m.
    pub at: [f64; 2],
    /// Curve or junction.
    pub kind: NodeKind,
    /// The roads that end here.
    pub roads: Vec<usize>,
}

impl Node {
    /// Where the lanes end, from the node's centre: at a junction the stop
    /// line, at a curve the start of the bend.
    pub fn trim(&self) -> f64 {
        match self.kind {
            NodeKind::Junction => JUNCTION_TRIM,
            NodeKind::Curve => CURVE_RADIUS,
        }
    }
}

/// A straight, two-lane road between two nodes.
#[derive(Debug, Clone, PartialEq)]
pub struct Road {
    /// Its first node.
    pub a: usize,
    /// Its second node.
    pub b: usize,
    /// Unit direction from `a` to `b`.
    pub dir: [f64; 2],
    /// From `a` to `b`, m.
    pub length: f64,
}

/// One lane of a road, in its direction of travel (traffic keeps right).
#[derive(Debug, Clone, PartialEq)]
pub struct Lane {
    /// The road.
    pub road: usize,
    /// The node it leaves.
    pub from: usize,
    /// The node it runs into (and ends before).
    pub to: usize,
    /// Its centre line.
    pub piece: Piece,
    /// The connectors out of it, at `to`.
    pub next: Vec<usize>,
}

/// What a connector does, as the route's high-level command names it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    /// Through a curve: no choice to make.
    Follow,
    /// Left at a junction.
    Left,
    /// Right at a junction.
    Right,
    /// Straight across a junction.
    Straight,
}

impl Turn {
    /// CARLA 0.8's high-level command for it (the planner's `directions`:
    /// 2 follow lane, 3 left, 4 right, 5 straight).
    pub const fn command(self) -> u8 {
        match self {
            Turn::Follow => 2,
            Turn::Left => 3,
            Turn::Right => 4,
            Turn::Straight => 5,
        }
    }
}

/// A path through a node from the end of one lane to the start of another.
#[derive(Debug, Clone, PartialEq)]
pub struct Connector {
    /// The node.
    pub node: usize,
    /// The lane it leaves.
    pub from: usize,
    /// The lane it joins.
    pub to: usize,
    /// What it does.
    pub turn: Turn,
    /// Its centre line.
    pub piece: Piece,
}

/// A building: an axis-aligned box on the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Building {
    /// Its footprint's lower-left corner, m.
    pub lo: [f64; 2],
    /// Its footprint's upper-right corner, m.
    pub hi: [f64; 2],
    /// Its height, m.
    pub height: f64,
    /// A draw in `[0, 1)` that picks its colour from the town's palette.
    pub tint: f64,
}

/// The centre line of a lane or a connector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Piece {
    /// A segment from `a` to `b`.
    Line {
        /// Start, m.
        a: [f64; 2],
        /// End, m.
        b: [f64; 2],
    },
    /// An arc of a circle.
    Arc {
        /// The circle's centre, m.
        centre: [f64; 2],
        /// Its radius, m.
        radius: f64,
        /// The angle of the start point seen from the centre, rad.
        start: f64,
        /// The angle turned, rad: positive counter-clockwise (a left turn).
        sweep: f64,
    },
}

impl Piece {
    /// Its length, m.
    pub fn length(&self) -> f64 {
        match *self {
            Piece::Line { a, b } => (b[0] - a[0]).hypot(b[1] - a[1]),
            Piece::Arc { radius, sweep, .. } => radius * sweep.abs(),
        }
    }

    /// The point `s` metres along it (clamped to the piece) and the heading
    /// of travel there, rad.
    pub fn at(&self, s: f64) -> ([f64; 2], f64) {
        let s = s.clamp(0.0, self.length());
        match *self {
            Piece::Line { a, b } => {
                let l = self.length().max(1e-12);
                let (dx, dy) = ((b[0] - a[0]) / l, (b[1] - a[1]) / l);
                ([a[0] + dx * s, a[1] + dy * s], dy.atan2(dx))
            }
            Piece::Arc {
                centre,
                radius,
                start,
                sweep,
            } => {
                let sign = sweep.signum();
                let t = start + sign * s / radius;
                let (sin, cos) = t.sin_cos();
                (
                    [centre[0] + radius * cos, centre[1] + radius * sin],
                    t + sign * FRAC_PI_2,
                )
            }
        }
    }

    /// Where the point `p` lies relative to the piece: how far along it
    /// (clamped to the piece) and how far to its left (negative: right), m.
    pub fn project(&self, p: [f64; 2]) -> (f64, f64) {
        match *self {
            Piece::Line { a, b } => {
                let l = self.length().max(1e-12);
                let (dx, dy) = ((b[0] - a[0]) / l, (b[1] - a[1]) / l);
                let (px, py) = (p[0] - a[0], p[1] - a[1]);
                ((px * dx + py * dy).clamp(0.0, l), dx * py - dy * px)
            }
            Piece::Arc {
                centre,
                radius,
                start,
                sweep,
            } => {
                let (px, py) = (p[0] - centre[0], p[1] - centre[1]);
                let sign = sweep.signum();
                let turned = wrap(sign * (py.atan2(px) - start));
                let sw = sweep.abs();
                // Outside the arc's angle: the nearer end.
                let along = if (0.0..=sw).contains(&turned) {
                    turned
                } else if wrap(turned).abs() <= wrap(turned - sw).abs() {
                    0.0
                } else {
                    sw
                };
                let rho = px.hypot(py);
                // Counter-clockwise travel has the centre on its left.
                (along * radius, sign * (radius - rho))
            }
        }
    }
}

/// An angle in `(−π, π]`.
pub(crate) fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI { r - t } else { r }
}

/// A town, built at start.
#[derive(Debug, Clone)]
pub struct Town {
    /// Which town.
    pub id: TownId,
    /// The road graph's nodes.
    pub nodes: Vec<Node>,
    /// Its roads.
    pub roads: Vec<Road>,
    /// Two lanes per road.
    pub lanes: Vec<Lane>,
    /// The paths through nodes.
    pub connectors: Vec<Connector>,
    /// The buildings.
    pub buildings: Vec<Building>,
    /// The ground.
    pub map: GroundMap,
}

impl Town {
    /// Build `id` with the buildings drawn from `seed`.
    pub fn build(id: TownId, seed: u64) -> Result<Town, TownError> {
        let table = id.table();
        let fail = |what: String| TownError {
            town: id.name(),
            what,
        };
        // Nodes: the lattice points that roads end at.
        let mut points: Vec<(usize, usize)> = Vec::new();
        for &(p, q) in table.roads {
            for n in [p, q] {
                if n.0 >= table.xs.len() || n.1 >= table.ys.len() {
                    return Err(fail(format!("road end {n:?} is off the lattice")));
                }
                if !points.contains(&n) {
                    points.push(n);
                }
            }
        }
        let mut nodes: Vec<Node> = points
            .iter()
            .map(|&(c, r)| Node {
                at: [table.xs[c], table.ys[r]],
                kind: NodeKind::Junction,
                roads: Vec::new(),
            })
            .collect();
        let index = |n: (usize, usize)| points.iter().position(|&m| m == n).unwrap_or(0);
        let mut roads = Vec::with_capacity(table.roads.len());
        for (k, &(p, q)) in table.roads.iter().enumerate() {
            let (a, b) = (index(p), index(q));
            let (pa, pb) = (nodes[a].at, nodes[b].at);
            let (dx, dy) = (pb[0] - pa[0], pb[1] - pa[1]);
            let length = dx.hypot(dy);
            if (dx != 0.0 && dy != 0.0) || length == 0.0 {
                return Err(fail(format!(
                    "road {k} {p:?}-{q:?} is not along a lattice line"
                )));
            }
            nodes[a].roads.push(k);
            nodes[b].roads.push(k);
            roads.push(Road {
                a,
                b,
                dir: [dx / length, dy / length],
                length,
            });
        }
        // Kinds, from the roads at each node.
        for (n, node) in nodes.iter_mut().enumerate() {
            let dirs: Vec<[f64; 2]> = node.roads.iter().map(|&r| outward(&roads[r], n)).collect();
            node.kind = match dirs.len() {
                2 if dot(dirs[0], dirs[1]).abs() < 1e-9 => NodeKind::Curve,
                2 => {
                    return Err(fail(format!(
                        "node {:?} joins two roads in a straight line (merge them)",
                        points[n]
                    )));
                }
                3 | 4 => NodeKind::Junction,
                d => return Err(fail(format!("node {:?} has {d} roads", points[n]))),
            };
        }
        for (k, road) in roads.iter().enumerate() {
            let need = nodes[road.a].trim() + nodes[road.b].trim() + 2.0 * DASH;
            if road.length < need {
                return Err(fail(format!(
                    "road {k} is {} m long, shorter than its ends need ({need} m)",
                    road.length
                )));
            }
            // No road runs through a node or across another road.
            for (n, node) in nodes.iter().enumerate() {
                if n != road.a && n != road.b && on_segment(&nodes, road, node.at) {
                    return Err(fail(format!("road {k} runs through node {:?}", points[n])));
                }
            }
            for (j, other) in roads.iter().enumerate().skip(k + 1) {
                if let Some(p) = crossing(&nodes, road, other) {
                    return Err(fail(format!(
                        "roads {k} and {j} cross at {p:?} without a node"
                    )));
                }
            }
        }
        let (lanes, connectors) = lanes(&nodes, &roads);
        // The ground.
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        for node in &nodes {
            for i in 0..2 {
                lo[i] = lo[i].min(node.at[i] - MARGIN);
                hi[i] = hi[i].max(node.at[i] + MARGIN);
            }
        }
        let cols = ((hi[0] - lo[0]) / CELL).ceil() as usize;
        let rows = ((hi[1] - lo[1]) / CELL).ceil() as usize;
        let mut map = GroundMap::new(lo, CELL, cols, rows, Surface::Grass)
            .ok_or_else(|| fail("an empty map".into()))?;
        paint(&mut map, &nodes, &roads);
        let buildings = place_buildings(&mut map, &nodes, &roads, &table.buildings, seed);
        Ok(Town {
            id,
            nodes,
            roads,
            lanes,
            connectors,
            buildings,
            map,
        })
    }

    /// The connectors out of `lane`.
    pub fn next(&self, lane: usize) -> impl Iterator<Item = &Connector> {
        self.lanes
            .get(lane)
            .into_iter()
            .flat_map(|l| l.next.iter().map(|&c| &self.connectors[c]))
    }
}

fn dot(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}

fn cross(a: [f64; 2], b: [f64; 2]) -> f64 {
    a[0] * b[1] - a[1] * b[0]
}

/// The unit direction along `road` away from node `n`.
fn outward(road: &Road, n: usize) -> [f64; 2] {
    if road.a == n {
        road.dir
    } else {
        [-road.dir[0], -road.dir[1]]
    }
}

fn on_segment(nodes: &[Node], road: &Road, p: [f64; 2]) -> bool {
    let a = nodes[road.a].at;
    let v = [p[0] - a[0], p[1] - a[1]];
    let u = dot(v, road.dir);
    cross(road.dir, v).abs() < 1e-9 && u > 0.0 && u < road.length
}

/// Where two axis-aligned roads cross strictly inside both, if they do.
fn crossing(nodes: &[Node], r: &Road, s: &Road) -> Option<[f64; 2]> {
    if cross(r.dir, s.dir).abs() < 0.5 {
        return None;
    }
    let (a, b) = (nodes[r.a].at, nodes[s.a].at);
    // r: a + t·dr, s: b + u·ds; solve with 2D cross products.
    let w = [b[0] - a[0], b[1] - a[1]];
    let den = cross(r.dir, s.dir);
    let t = cross(w, s.dir) / den;
    let u = cross(w, r.dir) / den;
    (t > 0.0 && t < r.length && u > 0.0 && u < s.length)
        .then(|| [a[0] + t * r.dir[0], a[1] + t * r.dir[1]])
}

/// Two lanes per road and the connectors through every node.
fn lanes(nodes: &[Node], roads: &[Road]) -> (Vec<Lane>, Vec<Connector>) {
    let half = LANE_WIDTH / 2.0;
    let mut lanes = Vec::with_capacity(2 * roads.len());
    for (k, road) in roads.iter().enumerate() {
        for (from, to) in [(road.a, road.b), (road.b, road.a)] {
            let (pf, pt) = (nodes[from].at, nodes[to].at);
            let d = outward(road, from);
            let right = [d[1], -d[0]];
            let (tf, tt) = (nodes[from].trim(), nodes[to].trim());
            let a = [
                pf[0] + d[0] * tf + right[0] * half,
                pf[1] + d[1] * tf + right[1] * half,
            ];
            let b = [
                pt[0] - d[0] * tt + right[0] * half,
                pt[1] - d[1] * tt + right[1] * half,
            ];
            lanes.push(Lane {
                road: k,
                from,
                to,
                piece: Piece::Line { a, b },
                next: Vec::new(),
            });
        }
    }
    let mut connectors = Vec::new();
    for i in 0..lanes.len() {
        for j in 0..lanes.len() {
            let (li, lj) = (&lanes[i], &lanes[j]);
            if li.to != lj.from || li.road == lj.road {
                continue;
            }
            let node = li.to;
            let d_in = outward(&roads[li.road], li.from);
            let d_out = outward(&roads[lj.road], lj.from);
            let (p_in, _) = li.piece.at(li.piece.length());
            let (p_out, _) = lj.piece.at(0.0);
            let turn_side = cross(d_in, d_out);
            let (turn, piece) = if dot(d_in, d_out) > 0.5 {
                (Turn::Straight, Piece::Line { a: p_in, b: p_out })
            } else {
                // A quarter circle tangent to both lanes: its centre is
                // off the incoming lane, on the side it turns to.
                let side = if turn_side > 0.0 {
                    [-d_in[1], d_in[0]]
                } else {
                    [d_in[1], -d_in[0]]
                };
                let radius = dot([p_out[0] - p_in[0], p_out[1] - p_in[1]], d_in);
                let centre = [p_in[0] + side[0] * radius, p_in[1] + side[1] * radius];
                let start = (p_in[1] - centre[1]).atan2(p_in[0] - centre[0]);
                let turn = match (nodes[node].kind, turn_side > 0.0) {
                    (NodeKind::Curve, _) => Turn::Follow,
                    (NodeKind::Junction, true) => Turn::Left,
                    (NodeKind::Junction, false) => Turn::Right,
                };
                (
                    turn,
                    Piece::Arc {
                        centre,
                        radius,
                        start,
                        sweep: FRAC_PI_2.copysign(turn_side),
                    },
                )
            };
            connectors.push(Connector {
                node,
                from: i,
                to: j,
                turn,
                piece,
            });
            let c = connectors.len() - 1;
            lanes[i].next.push(c);
        }
    }
    (lanes, connectors)
}

/// A part of the road net the painter visits.
#[derive(Clone, Copy)]
enum Feature {
    Road(usize),
    Junction(usize),
    Curve(usize),
}

/// Where a point lies in a feature: how far along (for dashes; for a road,
/// from its `a`), how far from the centre line (a junction: the Chebyshev
/// distance from its centre), or `None` outside it.
fn local(nodes: &[Node], roads: &[Road], f: Feature, p: [f64; 2]) -> Option<(f64, f64)> {
    match f {
        Feature::Road(k) => {
            let r = &roads[k];
            let a = nodes[r.a].at;
            let v = [p[0] - a[0], p[1] - a[1]];
            let u = dot(v, r.dir);
            let start = |n: usize| match nodes[n].kind {
                NodeKind::Junction => 0.0,
                NodeKind::Curve => CURVE_RADIUS,
            };
            (u >= start(r.a) && u <= r.length - start(r.b)).then(|| (u, cross(r.dir, v)))
        }
        Feature::Junction(n) => {
            let c = nodes[n].at;
            let (dx, dy) = ((p[0] - c[0]).abs(), (p[1] - c[1]).abs());
            // The kerb's corners are rounded (radius CORNER_KERB about the
            // corner of the junction's square), so that the inner side of a
            // car on a right turn stays on the road.
            if dx > ROAD_HALF && dy > ROAD_HALF {
                let r = (VERGE - dx).hypot(VERGE - dy);
                return Some((0.0, ROAD_HALF + (CORNER_KERB - r)));
            }
            Some((0.0, dx.max(dy)))
        }
        Feature::Curve(n) => {
            let node = &nodes[n];
            let e1 = outward(&roads[node.roads[0]], n);
            let e2 = outward(&roads[node.roads[1]], n);
            let c = [
                node.at[0] + CURVE_RADIUS * (e1[0] + e2[0]),
                node.at[1] + CURVE_RADIUS * (e1[1] + e2[1]),
            ];
            let v = [p[0] - c[0], p[1] - c[1]];
            // The quarter between the two roads, on the node's side.
            if dot(v, e1) > 0.0 || dot(v, e2) > 0.0 {
                return None;
            }
            let rho = v[0].hypot(v[1]);
            let angle = (-dot(v, e1)).atan2(-dot(v, e2)).abs();
            Some((angle * CURVE_RADIUS, rho - CURVE_RADIUS))
        }
    }
}

/// The world rectangle a feature may paint.
fn bounds(nodes: &[Node], roads: &[Road], f: Feature) -> ([f64; 2], [f64; 2]) {
    let pts: [[f64; 2]; 2] = match f {
        Feature::Road(k) => [nodes[roads[k].a].at, nodes[roads[k].b].at],
        Feature::Junction(n) => [nodes[n].at, nodes[n].at],
        Feature::Curve(n) => {
            let node = &nodes[n];
            let e1 = outward(&roads[node.roads[0]], n);
            let e2 = outward(&roads[node.roads[1]], n);
            [
                node.at,
                [
                    node.at[0] + CURVE_RADIUS * (e1[0] + e2[0]),
                    node.at[1] + CURVE_RADIUS * (e1[1] + e2[1]),
                ],
            ]
        }
    };
    let lo = [
        pts[0][0].min(pts[1][0]) - VERGE,
        pts[0][1].min(pts[1][1]) - VERGE,
    ];
    let hi = [
        pts[0][0].max(pts[1][0]) + VERGE,
        pts[0][1].max(pts[1][1]) + VERGE,
    ];
    (lo, hi)
}

/// Paint the road net in three passes, so that no feature's sidewalk covers
/// another's road and no road covers a marking: sidewalks and kerbs, then
/// asphalt, then the markings.
fn paint(map: &mut GroundMap, nodes: &[Node], roads: &[Road]) {
    let mut features: Vec<Feature> = (0..roads.len()).map(Feature::Road).collect();
    for (n, node) in nodes.iter().enumerate() {
        features.push(match node.kind {
            NodeKind::Junction => Feature::Junction(n),
            NodeKind::Curve => Feature::Curve(n),
        });
    }
    let dashed = |along: f64| along.rem_euclid(2.0 * DASH) < DASH;
    for &f in &features {
        let (lo, hi) = bounds(nodes, roads, f);
        map.paint(lo, hi, |x, y| {
            let (_, w) = local(nodes, roads, f, [x, y])?;
            let w = w.abs();
            if w > VERGE || w <= ROAD_HALF {
                None
            } else if w <= ROAD_HALF + KERB_WIDTH {
                Some(Surface::Kerb)
            } else {
                Some(Surface::Pavement)
            }
        });
    }
    for &f in &features {
        let (lo, hi) = bounds(nodes, roads, f);
        map.paint(lo, hi, |x, y| {
            let (_, w) = local(nodes, roads, f, [x, y])?;
            (w.abs() <= ROAD_HALF).then_some(Surface::Asphalt)
        });
    }
    for &f in &features {
        let (lo, hi) = bounds(nodes, roads, f);
        map.paint(lo, hi, |x, y| {
            let (u, w) = local(nodes, roads, f, [x, y])?;
            match f {
                Feature::Junction(_) => None,
                Feature::Curve(_) => {
                    (w.abs() <= LINE_HALF && dashed(u)).then_some(Surface::LaneLine)
                }
                Feature::Road(k) => {
                    let r = &roads[k];
                    let (na, nb) = (&nodes[r.a], &nodes[r.b]);
                    // Distance from each end's node.
                    let (ta, tb) = (u, r.length - u);
                    let at_junction =
                        |node: &Node, t: f64| node.kind == NodeKind::Junction && t < node.trim();
                    if w.abs() > ROAD_HALF {
                        return None;
                    }
                    // A stop line across the lane that runs into a junction:
                    // a→b keeps right of the centre line (w < 0), b→a left.
                    let stop = |node: &Node, t: f64, incoming: bool| {
                        node.kind == NodeKind::Junction
                            && incoming
                            && (JUNCTION_TRIM - STOP_LINE..=JUNCTION_TRIM).contains(&t)
                    };
                    if stop(nb, tb, w < 0.0) || stop(na, ta, w > 0.0) {
                        return Some(Surface::StopLine);
                    }
                    let crossing = |node: &Node, t: f64| {
                        node.kind == NodeKind::Junction && t >= CROSSING.0 && t <= CROSSING.1
                    };
                    if (crossing(na, ta) || crossing(nb, tb))
                        && w.abs() <= ROAD_HALF - 0.3
                        && (w + ROAD_HALF).rem_euclid(1.0) < 0.5
                    {
                        return Some(Surface::Crossing);
                    }
                    let inside = !at_junction(na, ta)
                        && !at_junction(nb, tb)
                        && (na.kind == NodeKind::Junction || ta >= CURVE_RADIUS)
                        && (nb.kind == NodeKind::Junction || tb >= CURVE_RADIUS);
                    (inside && w.abs() <= LINE_HALF && dashed(u)).then_some(Surface::LaneLine)
                }
            }
        });
    }
}

/// Buildings beside every road, both sides, drawn from `seed`; each stands
/// on grass only (never on a road, a sidewalk or another building) and its
/// footprint is painted.
fn place_buildings(
    map: &mut GroundMap,
    nodes: &[Node],
    roads: &[Road],
    style: &BuildingStyle,
    seed: u64,
) -> Vec<Building> {
    let mut draw = Draw::new(seed, stream::TOWN);
    let mut out = Vec::new();
    for road in roads {
        let a = nodes[road.a].at;
        let d = road.dir;
        let left = [-d[1], d[0]];
        for side in [1.0, -1.0] {
            let mut u = draw.uniform(0.0, style.gap.1);
            while u < road.length {
                let width = draw.uniform(style.width.0, style.width.1);
                let depth = draw.uniform(style.depth.0, style.depth.1);
                let w0 = VERGE + draw.uniform(style.setback.0, style.setback.1);
                let height = draw.uniform(style.height.0, style.height.1);
                let tint = draw.unit();
                let corners = [(u, w0), (u + width, w0 + depth)].map(|(u, w)| {
                    [
                        a[0] + d[0] * u + left[0] * w * side,
                        a[1] + d[1] * u + left[1] * w * side,
                    ]
                });
                let lo = [
                    corners[0][0].min(corners[1][0]),
                    corners[0][1].min(corners[1][1]),
                ];
                let hi = [
                    corners[0][0].max(corners[1][0]),
                    corners[0][1].max(corners[1][1]),
                ];
                if on_grass(map, lo, hi) {
                    map.fill_rect(lo, hi, Surface::Footprint);
                    out.push(Building {
                        lo,
                        hi,
                        height,
                        tint,
                    });
                }
                u += width + draw.uniform(style.gap.0, style.gap.1);
            }
        }
    }
    out
}

/// Whether every cell of a rectangle and a metre around it is grass.
fn on_grass(map: &GroundMap, lo: [f64; 2], hi: [f64; 2]) -> bool {
    let (mlo, mhi) = map.extent();
    if lo[0] - 1.0 < mlo[0] || lo[1] - 1.0 < mlo[1] || hi[0] + 1.0 > mhi[0] || hi[1] + 1.0 > mhi[1]
    {
        return false;
    }
    let step = map.cell();
    let mut y = lo[1] - 1.0;
    while y <= hi[1] + 1.0 {
        let mut x = lo[0] - 1.0;
        while x <= hi[0] + 1.0 {
            if map.at(x, y) != Surface::Grass {
                return false;
            }
            x += step;
        }
        y += step;
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    fn town(id: TownId) -> Town {
        Town::build(id, 1).unwrap()
    }

    #[test]
    fn both_towns_build_with_their_junctions_and_curves() {
        for (id, four, three, curves) in [(TownId::Town01, 1, 10, 4), (TownId::Town02, 0, 6, 4)] {
            let t = town(id);
            let count = |k: NodeKind, n: usize| {
                t.nodes
                    .iter()
                    .filter(|x| x.kind == k && x.roads.len() == n)
                    .count()
            };
            assert_eq!(count(NodeKind::Junction, 4), four, "{id:?} 4-way");
            assert_eq!(count(NodeKind::Junction, 3), three, "{id:?} T");
            assert_eq!(count(NodeKind::Curve, 2), curves, "{id:?} curves");
            assert_eq!(t.lanes.len(), 2 * t.roads.len());
            assert!(
                t.buildings.len() > 20,
                "{id:?}: {} buildings",
                t.buildings.len()
            );
        }
    }

    #[test]
    fn every_lane_leads_on_and_every_lane_is_reached() {
        for id in TownId::ALL {
            let t = town(id);
            let mut reached = vec![false; t.lanes.len()];
            for (i, lane) in t.lanes.iter().enumerate() {
                let turns: Vec<Turn> = t.next(i).map(|c| c.turn).collect();
                let node = &t.nodes[lane.to];
                match node.kind {
                    NodeKind::Curve => assert_eq!(turns, [Turn::Follow]),
                    // No U-turns: one connector per other road.
                    NodeKind::Junction => assert_eq!(turns.len(), node.roads.len() - 1),
                }
                for c in t.next(i) {
                    reached[c.to] = true;
                }
            }
            assert!(reached.iter().all(|&r| r), "{id:?}");
        }
    }

    #[test]
    fn connectors_join_their_lanes_end_to_start_with_matching_headings() {
        for id in TownId::ALL {
            let t = town(id);
            for c in &t.connectors {
                let (from, to) = (&t.lanes[c.from].piece, &t.lanes[c.to].piece);
                let (p0, h0) = from.at(from.length());
                let (q0, g0) = c.piece.at(0.0);
                let (q1, g1) = c.piece.at(c.piece.length());
                let (p1, h1) = to.at(0.0);
                for (p, q) in [(p0, q0), (p1, q1)] {
                    assert!((p[0] - q[0]).hypot(p[1] - q[1]) < 1e-9, "{c:?}");
                }
                for (h, g) in [(h0, g0), (h1, g1)] {
                    assert!(wrap(h - g).abs() < 1e-9, "{c:?}: {h} {g}");
                }
                if let Piece::Arc { radius, .. } = c.piece {
                    let want = match c.turn {
                        Turn::Right => JUNCTION_TRIM - LANE_WIDTH / 2.0,
                        Turn::Left => JUNCTION_TRIM + LANE_WIDTH / 2.0,
                        Turn::Follow => radius,
                        Turn::Straight => f64::NAN,
                    };
                    assert!((radius - want).abs() < 1e-9, "{c:?}");
                }
            }
        }
    }

    #[test]
    fn a_piece_projects_its_own_points_back_and_measures_the_offset() {
        let line = Piece::Line {
            a: [0.0, 0.0],
            b: [10.0, 0.0],
        };
        assert_eq!(line.project([4.0, 1.5]), (4.0, 1.5));
        assert_eq!(line.project([-3.0, -2.0]), (0.0, -2.0));
        // A left turn around (0, 5), from (0, 0) heading east.
        let arc = Piece::Arc {
            centre: [0.0, 5.0],
            radius: 5.0,
            start: -FRAC_PI_2,
            sweep: FRAC_PI_2,
        };
        let (end, heading) = arc.at(arc.length());
        assert!((end[0] - 5.0).abs() < 1e-9 && (end[1] - 5.0).abs() < 1e-9);
        assert!((heading - FRAC_PI_2).abs() < 1e-9);
        for s in [0.0, 1.0, 3.9, arc.length()] {
            let (p, h) = arc.at(s);
            // A point 0.5 m to the left of travel is 0.5 m nearer the centre.
            let q = [p[0] - 0.5 * h.sin(), p[1] + 0.5 * h.cos()];
            let (s2, lat) = arc.project(q);
            assert!(
                (s2 - s).abs() < 1e-9 && (lat - 0.5).abs() < 1e-9,
                "{s}: {s2} {lat}"
            );
        }
        // Before the start and past the end, the nearer end.
        assert!(arc.project([-1.0, -1.0]).0 < 1e-9);
        assert!((arc.project([6.0, 7.0]).0 - arc.length()).abs() < 1e-9);
        // A right turn: the centre is on the right.
        let right = Piece::Arc {
            centre: [0.0, -5.0],
            radius: 5.0,
            start: FRAC_PI_2,
            sweep: -FRAC_PI_2,
        };
        assert!((right.project([1.0, -0.5]).1 - (-(5.0 - 4.5f64.hypot(1.0)))).abs() < 1e-9);
    }

    #[test]
    fn the_ground_shows_lanes_lines_kerbs_stop_lines_and_crossings_where_the_layout_puts_them() {
        let t = town(TownId::Town01);
        // A straight stretch of the bottom road, (0,0)-(192,0), at x = 100.
        let m = &t.map;
        assert_eq!(m.at(100.0, 2.0), Surface::Asphalt);
        assert_eq!(m.at(100.0, -2.0), Surface::Asphalt);
        assert_eq!(m.at(100.0, ROAD_HALF + 0.15), Surface::Kerb);
        assert_eq!(m.at(100.0, -(ROAD_HALF + 1.5)), Surface::Pavement);
        // The centre line is dashed: paint, then a gap.
        let line: Vec<bool> = (0..60)
            .map(|k| m.at(100.0 + 0.1 * k as f64 + 0.05, 0.0) == Surface::LaneLine)
            .collect();
        assert!(line.contains(&true) && line.contains(&false));
        // The T junction at (192, 0): eastbound traffic stops on the right
        // lane 7.5 m before its centre, crossings from 4.5 m to 6.5 m out.
        assert_eq!(m.at(192.0 - JUNCTION_TRIM + 0.2, -2.0), Surface::StopLine);
        assert_eq!(m.at(192.0 - JUNCTION_TRIM + 0.2, 2.0), Surface::Asphalt);
        let zebra: Vec<Surface> = (0..14)
            .map(|k| m.at(192.0 - 5.5, -3.7 + 0.5 * k as f64 + 0.25))
            .collect();
        assert!(zebra.contains(&Surface::Crossing) && zebra.contains(&Surface::Asphalt));
        // No paint in the junction's square; sidewalk in its corners.
        assert_eq!(m.at(192.0, 0.0), Surface::Asphalt);
        assert_eq!(m.at(192.0 + 5.5, 5.5), Surface::Pavement);
        // The T's closed side (south) is sidewalk, then grass.
        assert_eq!(m.at(192.0, -5.5), Surface::Pavement);
        assert_eq!(m.at(192.0, -(VERGE + 0.3)), Surface::Grass);
        // The curve at (0, 0): its centre line 14 m from the curve's centre.
        let c = [CURVE_RADIUS, CURVE_RADIUS];
        let p = |r: f64| [c[0] - r * 0.6, c[1] - r * 0.8];
        let on = |r: f64| m.at(p(r)[0], p(r)[1]);
        assert_eq!(on(CURVE_RADIUS + 2.0), Surface::Asphalt);
        assert_eq!(on(CURVE_RADIUS - 2.0), Surface::Asphalt);
        assert_eq!(on(CURVE_RADIUS + ROAD_HALF + 1.5), Surface::Pavement);
        assert_eq!(on(CURVE_RADIUS + VERGE + 1.0), Surface::Grass);
        // Every lane's centre is on asphalt along its length.
        for lane in &t.lanes {
            let l = lane.piece.length();
            for k in 0..=20 {
                let (p, _) = lane.piece.at(l * k as f64 / 20.0);
                let s = m.at(p[0], p[1]);
                assert!(
                    matches!(s, Surface::Asphalt | Surface::StopLine | Surface::Crossing),
                    "{lane:?} at {p:?}: {s:?}"
                );
            }
        }
    }

    #[test]
    fn buildings_stand_on_grass_off_the_roads_and_do_not_overlap() {
        for id in TownId::ALL {
            let t = town(id);
            for (i, b) in t.buildings.iter().enumerate() {
                assert!(b.hi[0] > b.lo[0] && b.hi[1] > b.lo[1] && b.height > 0.0);
                for lane in &t.lanes {
                    let (p, _) = lane.piece.at(lane.piece.length() / 2.0);
                    assert!(
                        !(p[0] > b.lo[0] && p[0] < b.hi[0] && p[1] > b.lo[1] && p[1] < b.hi[1])
                    );
                }
                for c in &t.buildings[i + 1..] {
                    let apart = b.hi[0] <= c.lo[0]
                        || c.hi[0] <= b.lo[0]
                        || b.hi[1] <= c.lo[1]
                        || c.hi[1] <= b.lo[1];
                    assert!(apart, "{id:?}: {b:?} {c:?}");
                }
            }
        }
    }

    #[test]
    fn one_seed_gives_one_town_and_another_seed_other_buildings() {
        let (a, b, c) = (
            Town::build(TownId::Town02, 5).unwrap(),
            Town::build(TownId::Town02, 5).unwrap(),
            Town::build(TownId::Town02, 6).unwrap(),
        );
        assert_eq!(a.buildings, b.buildings);
        assert_ne!(a.buildings, c.buildings);
        assert_eq!(a.lanes, c.lanes);
    }

    #[test]
    fn town_names_parse() {
        assert_eq!(TownId::parse("town02"), Some(TownId::Town02));
        assert_eq!(TownId::parse("Town03"), None);
    }
}
