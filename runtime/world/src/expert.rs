//! The expert driver: privileged (it knows the route, the light states and
//! every agent), and labelled as CARLA100's data collector labels.
//!
//! Owns [`Expert`] (one decision per tick: the controls and CARLA100's
//! three speed factors) and [`Noiser`] (the data collector's noise).
//!
//! **Labels** are CARLA100's (carla-simulator/data-collector,
//! `carla/agent/modules/obstacle_avoidance.py`): speed factors in [0, 1],
//! 1 free and 0 must stop, the expert's target speed scaled by the least:
//! - `stop_traffic_lights`: a light not green at the end of the lane, the
//!   distance `d` from the car's front to its stop line: `d / 40` within
//!   40 m, 0 within 10 m. (The collector ignores a light closer than 6 m,
//!   being past it; ours ignores, while the car moves, a yellow it can no
//!   longer stop for at 4 m/s² and any light once its front is over the
//!   line, so that it never stops over the line or crosses on red; a car
//!   standing over the line, having yielded there, waits for green.)
//! - `stop_pedestrian`: a pedestrian on the road ahead, within 6 m of the
//!   route's centre line (the collector's angle thresholds, 0.15 rad at 35
//!   m and 0.5 rad at 12 m, cover about as much): `d / 70` within 35 m, 0
//!   within 12 m.
//! - `stop_vehicle`: a vehicle in the route's lane ahead (its centre
//!   within 2 m of the route's line, or any corner within the car's half
//!   width and 0.5 m of it: a leader turning off is in the way until its
//!   tail has cleared the route), `d` to its centre: `d / 30` within
//!   15 m, 0 within 7.5 m; and, approaching a junction, a vehicle on or
//!   committed to a path that crosses the route's there, with the light's
//!   ramp to the stop line (ours: the collector's expert relied on CARLA's
//!   own traffic to yield).
//!
//! **Control**: steering by pure pursuit of a point on the route `4 + 0.3
//! v` m ahead of the rear axle, the point of a bicycle that moves along its
//! heading, so that the law is exact for the model the car follows (ours:
//! the collector steers by the angle to a waypoint with a gain of 0.7; the
//! same pursuit from the car's centre cut the junctions' right turns onto
//! the pavement); speed by the collector's law, in km/h: a target of 36
//! km/h, 20 in curves and 15 in turns at junctions, times the speed factor;
//! `throttle = clamp(1.3 · K · (target − v), 0, 0.75)`, `brake = 0.35 · K ·
//! (v − target)` when that exceeds 0.5 · 0.35, with `K = 0.25 + 0.2 · 0.1`
//! (its PID, which keeps no integral, at 10 Hz).
//!
//! **Noise** ([`Noiser`]) is the collector's: on a share of episodes (20 %
//! lateral, 20 % longitudinal, drawn apart), once per second of simulation
//! time a noise event starts with probability `frequency / 61` (25 lateral,
//! 15 longitudinal), ramps at `0.03 · intensity` per second to at most
//! 0.55 for `min_time + U(0.5, 2.0)` s and back down (from `0.02 ·
//! intensity · time`, as the collector's code has it) to zero; the
//! lateral noise is scaled by `25 / (2.3 · km/h + 5)` and added to the
//! steer, the longitudinal one added to the throttle (positive) or the
//! brake (negative). The collector timed it on the wall clock; ours is on
//! the simulation clock, so it is the same at any speed of simulation.
//! Pure computation; never allocates; never panics.

use crate::classes::LightState;
use crate::draw::{Draw, stream};
use crate::episode::Episode;
use crate::town::{Turn, wrap};
use crate::traffic::{On, VEHICLE_SIZE, piece};
use crate::vehicle::{Car, Control};

/// One tick's decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    /// The expert's controls (the labels).
    pub control: Control,
    /// CARLA100's speed factor for traffic lights (1 free, 0 stop).
    pub stop_traffic_lights: f64,
    /// For pedestrians.
    pub stop_pedestrian: f64,
    /// For vehicles.
    pub stop_vehicle: f64,
}

impl Default for Decision {
    /// No controls, nothing to stop for.
    fn default() -> Decision {
        Decision {
            control: Control::default(),
            stop_traffic_lights: 1.0,
            stop_pedestrian: 1.0,
            stop_vehicle: 1.0,
        }
    }
}

/// The expert.
#[derive(Debug, Clone, Copy, Default)]
pub struct Expert;

/// Target speeds, km/h: straight, in a curve, in a junction's turn.
const TARGET: (f64, f64, f64) = (36.0, 20.0, 15.0);
/// How far to either side of the route a pedestrian on the road counts,
/// m: the whole road (both lanes and a metre), about what the collector's
/// angle thresholds cover (0.15 rad at 35 m, 0.5 rad at 12 m).
const PEDESTRIAN_REACH: f64 = crate::town::ROAD_HALF + 2.0;
/// Pure pursuit's look-ahead from the rear axle, m: `LOOK.0 + LOOK.1 · v`.
const LOOK: (f64, f64) = (4.0, 0.3);
/// The margin beside the car within which another vehicle's corner is in
/// its way, m.
const CLEARANCE: f64 = 0.5;
/// The speed law's gain per km/h.
const GAIN: f64 = 0.25 + 0.2 * 0.1;

impl Expert {
    /// What to do now in `ep`.
    pub fn decide(&self, ep: &Episode<'_>) -> Decision {
        let town = ep.town;
        let pose = ep.ego.pose;
        let v = ep.ego.speed;
        // The route ahead as (piece, distance from the car to its start).
        let (k, s_here) = ep.place();
        let pieces = &ep.route.pieces;
        let mut ahead = [(pieces[k], -s_here); 4];
        let mut n = 1;
        let mut start = piece(town, pieces[k]).length() - s_here;
        for &p in pieces.iter().skip(k + 1).take(3) {
            ahead[n] = (p, start);
            start += piece(town, p).length();
            n += 1;
        }
        let point_at = |d: f64| -> ([f64; 2], f64) {
            let mut last = ahead[0];
            for &(p, off) in &ahead[..n] {
                if off <= d {
                    last = (p, off);
                }
            }
            piece(town, last.0).at(d - last.1)
        };
        // Where a point lies along the route ahead: distance and offset.
        let along = |q: [f64; 2]| -> Option<(f64, f64)> {
            let mut best: Option<(f64, f64)> = None;
            for &(p, off) in &ahead[..n] {
                let pc = piece(town, p);
                let (s, lat) = pc.project(q);
                // Ahead of the car only: what is behind it is not in its way.
                if s > 0.0
                    && s < pc.length()
                    && off + s > 0.0
                    && best.is_none_or(|(_, l)| lat.abs() < l.abs())
                {
                    best = Some((off + s, lat));
                }
            }
            best
        };
        // Steering: pure pursuit.
        let half = Car::WHEELBASE / 2.0;
        let rear = [
            pose.x - half * pose.yaw.cos(),
            pose.y - half * pose.yaw.sin(),
        ];
        let look = LOOK.0 + LOOK.1 * v;
        let (target, _) = point_at(look - half);
        let (dx, dy) = (target[0] - rear[0], target[1] - rear[1]);
        let alpha = wrap(dy.atan2(dx) - pose.yaw);
        let delta = (2.0 * Car::WHEELBASE * alpha.sin() / dx.hypot(dy).max(0.5)).atan();
        // CARLA's positive steer turns right: the wheels' angle at full
        // left lock is the scale.
        let full = ep.dynamics.wheel_angle(-1.0, v);
        let steer = (-delta / full).clamp(-1.0, 1.0);
        // Speed factors.
        let front = Car::LENGTH / 2.0;
        let stop_traffic_lights = match ep.light_ahead() {
            Some((state, d)) if state != LightState::Green && d > -front => {
                // Moving, and too near to stop at 4 m/s² on yellow, or
                // already over the line: go on. A car standing (it yielded
                // over the line, say) waits for the next green.
                let committed = v > 0.5
                    && d < v * v / (2.0 * 4.0) + 0.5
                    && (state == LightState::Yellow || d <= 0.0);
                if committed {
                    1.0
                } else {
                    ramp(d, 10.0, 40.0, 40.0)
                }
            }
            _ => 1.0,
        };
        let mut stop_pedestrian: f64 = 1.0;
        for p in &ep.traffic.pedestrians {
            let on_road = matches!(
                town.map.at(p.at[0], p.at[1]).class(),
                crate::classes::Class::Road | crate::classes::Class::RoadLine
            );
            if let (true, Some((d, lat))) = (on_road, along(p.at))
                && lat.abs() < PEDESTRIAN_REACH
            {
                stop_pedestrian = stop_pedestrian.min(ramp(d, 12.0, 35.0, 70.0));
            }
        }
        let mut stop_vehicle: f64 = 1.0;
        for o in &ep.traffic.vehicles {
            let (c, h) = piece(town, o.place.on).at(o.place.s);
            let Some((d, lat)) = along(c) else {
                continue;
            };
            // In the way when its centre is in the route's lane, or, near,
            // any corner of it is within the car's width of the route's
            // line (a leader turning off across the route is still in the
            // way until its tail has cleared it).
            let in_way = lat.abs() < 2.0
                || (d < 20.0
                    && corners(c, h).iter().any(|&q| {
                        along(q).is_some_and(|(_, l)| l.abs() < Car::WIDTH / 2.0 + CLEARANCE)
                    }));
            if in_way {
                stop_vehicle = stop_vehicle.min(ramp(d, 7.5, 15.0, 30.0));
            }
        }
        // At a junction, yield to a vehicle on, or committed to, a path
        // that crosses the route's (the traffic's own rule, which it keeps
        // for the ego car too: the one nearer its line goes first).
        if let (On::Lane(l), Some(&On::Connector(c))) = (pieces[k], pieces.get(k + 1)) {
            let left = town.lanes[l].piece.length() - s_here;
            if left < 40.0 && ep.traffic.junction_taken(town, c, left, None, None) {
                stop_vehicle = stop_vehicle.min(ramp(left - front, 10.0, 40.0, 40.0));
            }
        }
        let factor = stop_traffic_lights.min(stop_pedestrian).min(stop_vehicle);
        // Target speed by what the route does near here.
        let mut target_kmh = TARGET.0;
        for &(p, off) in &ahead[..n] {
            if let On::Connector(c) = p
                && off < 15.0
                && off + piece(town, p).length() > 0.0
            {
                target_kmh = target_kmh.min(match town.connectors[c].turn {
                    Turn::Straight => TARGET.0,
                    Turn::Follow => TARGET.1,
                    Turn::Left | Turn::Right => TARGET.2,
                });
            }
        }
        let target_kmh = target_kmh * factor;
        let err = target_kmh - v * 3.6;
        let throttle = (1.3 * GAIN * err).clamp(0.0, 0.75);
        let pid = -GAIN * err;
        let brake = if pid > 0.5 {
            (0.35 * pid).min(1.0)
        } else {
            0.0
        };
        // Hold the car once stopped for a reason.
        let brake = if factor < 0.05 && v < 0.5 { 1.0 } else { brake };
        Decision {
            control: Control {
                steer,
                throttle: if brake > 0.0 { 0.0 } else { throttle },
                brake,
            },
            stop_traffic_lights,
            stop_pedestrian,
            stop_vehicle,
        }
    }
}

/// The corners of a vehicle at `c` heading `h`.
fn corners(c: [f64; 2], h: f64) -> [[f64; 2]; 4] {
    let (s, co) = h.sin_cos();
    let (a, b) = (VEHICLE_SIZE[0] / 2.0, VEHICLE_SIZE[1] / 2.0);
    [(a, b), (a, -b), (-a, b), (-a, -b)]
        .map(|(x, y)| [c[0] + co * x - s * y, c[1] + s * x + co * y])
}

/// 0 within `stop`, `d / scale` within `slow`, 1 beyond.
fn ramp(d: f64, stop: f64, slow: f64, scale: f64) -> f64 {
    if d < stop {
        0.0
    } else if d < slow {
        (d / scale).min(1.0)
    } else {
        1.0
    }
}

/// Where the collector's ramp down starts: 0.02·I·T (not the peak), from
/// which it falls at 0.03·I per second; ours ends at zero where the
/// collector's runs on past it.
fn from_peak(rise: f64, intensity: f64, sign: f64) -> f64 {
    (rise * 0.02 * intensity + sign.abs()).min(0.55)
}

/// Which control a noiser perturbs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoiseKind {
    /// The steer ("Spike").
    Lateral,
    /// Throttle and brake ("Throttle").
    Longitudinal,
}

/// The data collector's noise generator, on the simulation clock.
#[derive(Debug, Clone)]
pub struct Noiser {
    kind: NoiseKind,
    frequency: f64,
    intensity: f64,
    min_time: f64,
    /// The current event: its sign, start, length and when it turned back.
    event: Option<(f64, f64, f64, Option<f64>)>,
    next_draw: f64,
    draw: Draw,
}

impl Noiser {
    /// A noiser of `kind` as the collector makes it (lateral: frequency 25,
    /// intensity 4 ± 2, at least 0.5 s; longitudinal: 15, 10 ± 2, 2.0 s).
    pub fn new(kind: NoiseKind, seed: u64) -> Noiser {
        let mut draw = Draw::new(seed ^ kind as u64, stream::NOISE);
        let (frequency, intensity, min_time) = match kind {
            NoiseKind::Lateral => (25.0, 4.0, 0.5),
            NoiseKind::Longitudinal => (15.0, 10.0, 2.0),
        };
        let intensity = intensity + (draw.below(5) as f64 - 2.0);
        Noiser {
            kind,
            frequency,
            intensity,
            min_time,
            event: None,
            next_draw: 1.0,
            draw,
        }
    }

    /// The noise at time `t` (s, non-decreasing between calls).
    pub fn noise(&mut self, t: f64) -> f64 {
        if self.event.is_none() && t >= self.next_draw {
            self.next_draw = t + 1.0;
            if (self.draw.below(61) as f64) < self.frequency {
                let sign = if self.draw.chance(0.5) { 0.001 } else { -0.001 };
                let length = self.min_time + self.draw.below(151) as f64 / 100.0 + 0.5;
                self.event = Some((sign, t, length, None));
            }
        }
        let Some((sign, start, length, back)) = self.event else {
            return 0.0;
        };
        let rate = 0.03 * self.intensity;
        match back {
            None if t - start < length => {
                (sign + sign.signum() * (t - start) * rate).clamp(-0.55, 0.55)
            }
            None => {
                self.event = Some((sign, start, length, Some(t)));
                (sign + sign.signum() * length * rate).clamp(-0.55, 0.55)
            }
            Some(end)
                if t - end <= length
                    && from_peak(end - start, self.intensity, sign) > (t - end) * rate =>
            {
                sign.signum() * (from_peak(end - start, self.intensity, sign) - (t - end) * rate)
            }
            Some(_) => {
                self.event = None;
                self.next_draw = t + 1.0;
                0.0
            }
        }
    }

    /// Apply the noise at `t` to the expert's control (speed in m/s).
    pub fn apply(&mut self, t: f64, control: &Control, speed: f64) -> Control {
        let n = self.noise(t);
        let mut c = *control;
        match self.kind {
            NoiseKind::Lateral => {
                c.steer = (c.steer + n * (25.0 / (2.3 * speed * 3.6 + 5.0))).clamp(-1.0, 1.0);
            }
            NoiseKind::Longitudinal => {
                if n > 0.0 {
                    c.throttle = (c.throttle + n).clamp(0.0, 1.0);
                } else {
                    c.brake = (c.brake - n).clamp(0.0, 1.0);
                }
            }
        }
        c
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::{Episode, plan};
    use crate::render::buildings;
    use crate::town::{NodeKind, Town, TownId};
    use crate::traffic::{Pedestrian, Place, Vehicle};

    const DT: f64 = 0.1;

    fn drive(ep: &mut Episode<'_>, seconds: f64) -> Vec<(f64, Decision)> {
        let mut log = Vec::new();
        for _ in 0..(seconds / DT) as usize {
            let d = Expert.decide(ep);
            ep.step(&d.control, DT);
            log.push((ep.ego.speed, d));
            if ep.at_goal() {
                break;
            }
        }
        log
    }

    /// A lane that runs into a junction, long enough to reach speed.
    fn lane_into_junction(town: &Town) -> usize {
        (0..town.lanes.len())
            .find(|&i| {
                town.nodes[town.lanes[i].to].kind == NodeKind::Junction
                    && town.lanes[i].piece.length() > 80.0
            })
            .unwrap()
    }

    #[test]
    fn the_expert_drives_a_route_to_its_goal_in_its_lane() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let statics = buildings(&town);
        let route = plan(&town, 0, 5.0, 30, 20.0).unwrap();
        let length = route.length(&town);
        let mut ep = Episode::new(&town, route, 0, 0, 1, &statics);
        let log = drive(&mut ep, length / 3.0 + 120.0);
        assert!(ep.at_goal(), "reached the goal: {} m left", ep.remaining());
        assert!(!ep.measurements.collided());
        let fastest = log.iter().map(|l| l.0).fold(0.0, f64::max) * 3.6;
        assert!(
            (30.0..40.0).contains(&fastest),
            "cruises near 36 km/h: {fastest}"
        );
        assert_eq!(ep.command(), 0, "REACH_GOAL at the goal");
    }

    #[test]
    fn the_expert_stops_before_the_line_on_red_and_goes_on_green() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let statics = buildings(&town);
        let lane = lane_into_junction(&town);
        let c = town.lanes[lane].next[0];
        let to = town.connectors[c].to;
        let route = plan(&town, lane, 10.0, to, 30.0).unwrap();
        let mut ep = Episode::new(&town, route, 0, 0, 2, &statics);
        // Wait for a red that starts when the car is ~40 m from the line.
        let mut stopped_on_red = false;
        let mut crossed = false;
        for _ in 0..1200 {
            let d = Expert.decide(&ep);
            ep.step(&d.control, DT);
            if let Some((LightState::Red, dist)) = ep.light_ahead()
                && ep.ego.speed < 0.05
                && dist > 0.0
            {
                stopped_on_red = true;
                assert_eq!(d.stop_traffic_lights, 0.0);
            }
            if ep.progress > 0 {
                crossed = true;
                break;
            }
        }
        assert!(crossed, "it went on at green");
        assert_eq!(ep.measurements.red_lights, 0);
        // Over many phases (starts spread over the cycle) it never crosses
        // on red and stops at least once.
        let mut stops = u32::from(stopped_on_red);
        for seed in 0..8 {
            let route = plan(&town, lane, 10.0, to, 30.0).unwrap();
            let mut ep = Episode::new(&town, route, 0, 0, seed, &statics);
            let log = drive(&mut ep, 90.0);
            assert_eq!(ep.measurements.red_lights, 0, "seed {seed}");
            stops += u32::from(
                log.iter()
                    .any(|(v, d)| *v < 0.05 && d.stop_traffic_lights == 0.0),
            );
        }
        assert!(stops >= 2, "it met red lights: {stops}");
    }

    #[test]
    fn the_expert_stops_for_a_crossing_pedestrian_and_behind_a_stopped_car() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let statics = buildings(&town);
        // The bottom road's eastbound lane, a long straight.
        let lane = (0..town.lanes.len())
            .max_by(|&a, &b| {
                town.lanes[a]
                    .piece
                    .length()
                    .total_cmp(&town.lanes[b].piece.length())
            })
            .unwrap();
        let l = town.lanes[lane].piece.length();
        let route = plan(&town, lane, 5.0, lane, l - 5.0).unwrap();
        let mut ep = Episode::new(&town, route.clone(), 0, 0, 3, &statics);
        // A pedestrian standing in our lane 60 m on.
        let (p, h) = town.lanes[lane].piece.at(65.0);
        ep.traffic.pedestrians.push(Pedestrian {
            at: p,
            heading: h + std::f64::consts::FRAC_PI_2,
            speed: 0.0,
            road: town.lanes[lane].road,
            side: 1.0,
            dir: 1.0,
            crossing_to: Some(100.0),
            colour: [0, 0, 0],
        });
        let log = drive(&mut ep, 40.0);
        assert!(!ep.measurements.collided());
        assert!(
            log.iter()
                .any(|(v, d)| *v < 0.05 && d.stop_pedestrian == 0.0),
            "stopped for the pedestrian"
        );
        let (s, _) = town.lanes[lane]
            .piece
            .project([ep.ego.pose.x, ep.ego.pose.y]);
        assert!(
            (50.0..60.0).contains(&s),
            "stopped 12 m short of it: at {s}"
        );
        // The pedestrian leaves: the car drives on.
        ep.traffic.pedestrians.clear();
        drive(&mut ep, 10.0);
        assert!(ep.ego.speed > 5.0);
        // A stopped car ahead.
        let mut ep = Episode::new(&town, route, 0, 0, 3, &statics);
        ep.traffic.vehicles.push(Vehicle {
            place: Place {
                on: On::Lane(lane),
                s: 70.0,
            },
            next: town.lanes[lane].next[0],
            speed: 0.0,
            desired: 0.0,
            colour: [0, 0, 0],
        });
        let log = drive(&mut ep, 40.0);
        assert!(!ep.measurements.collided());
        assert!(log.iter().any(|(v, d)| *v < 0.05 && d.stop_vehicle == 0.0));
        // The car ahead leaves: the car drives on.
        ep.traffic.vehicles.clear();
        drive(&mut ep, 10.0);
        assert!(ep.ego.speed > 5.0, "drives on: {} m/s", ep.ego.speed);
    }

    #[test]
    fn the_expert_waits_behind_a_leader_stopped_while_turning_off_across_its_route() {
        let town = Town::build(TownId::Town01, 1).unwrap();
        let statics = buildings(&town);
        // A lane into a 4-way junction: one connector left, one straight.
        let (lane, left, straight) = (0..town.lanes.len())
            .find_map(|l| {
                let next = &town.lanes[l].next;
                let of = |t: Turn| next.iter().copied().find(|&c| town.connectors[c].turn == t);
                (town.lanes[l].piece.length() > 60.0)
                    .then_some(())
                    .and(of(Turn::Left).zip(of(Turn::Straight)))
                    .map(|(a, b)| (l, a, b))
            })
            .unwrap();
        let to = town.connectors[straight].to;
        let len = town.lanes[lane].piece.length();
        let route = plan(&town, lane, len - 40.0, to, 30.0).unwrap();
        let mut ep = Episode::new(&town, route, 0, 0, 4, &statics);
        // Stopped 7.5 m into its left turn: its centre is off our line by
        // more than the lane's half, its tail still across it.
        let (c, _) = town.connectors[left].piece.at(7.5);
        let (s, lat) = town.connectors[straight].piece.project(c);
        assert!(lat.abs() > 2.0 && s > 0.0, "off our line: {lat}");
        ep.traffic.vehicles.push(Vehicle {
            place: Place {
                on: On::Connector(left),
                s: 7.5,
            },
            next: left,
            speed: 0.0,
            desired: 0.0,
            colour: [0, 0, 0],
        });
        // Whatever the light says, the car never reaches it.
        let log = drive(&mut ep, 60.0);
        assert!(!ep.measurements.collided(), "{:?}", ep.measurements);
        assert!(
            log.iter().any(|(v, d)| *v < 0.05 && d.stop_vehicle == 0.0),
            "it stopped for the leader"
        );
    }

    #[test]
    fn noise_comes_in_triangles_within_the_collectors_bounds() {
        let mut n = Noiser::new(NoiseKind::Longitudinal, 3);
        let mut peak: f64 = 0.0;
        let mut events = 0;
        let mut was = 0.0;
        for k in 0..6000 {
            let v = n.noise(k as f64 * 0.1);
            assert!(v.abs() <= 0.55 + 1e-12);
            peak = peak.max(v.abs());
            if was == 0.0 && v != 0.0 {
                events += 1;
            }
            was = v;
        }
        assert!(
            peak > 0.2 && events > 10,
            "peak {peak}, {events} events in 10 min"
        );
        let c = Control {
            steer: 0.0,
            throttle: 0.5,
            brake: 0.0,
        };
        let mut lat = Noiser::new(NoiseKind::Lateral, 1);
        let noisy: Vec<Control> = (0..600)
            .map(|k| lat.apply(k as f64 * 0.1, &c, 8.0))
            .collect();
        assert!(noisy.iter().any(|x| x.steer != 0.0));
        assert!(
            noisy
                .iter()
                .all(|x| x.throttle == 0.5 && x.steer.abs() <= 1.0)
        );
    }
}
