//! The traffic lights of a town: one per lane that runs into a junction,
//! a fixed-time controller per junction.
//!
//! Owns [`Lights`]: the roads along the world's `x` get green while those
//! along `y` have red, then the other way round: [`GREEN`] 10 s, [`YELLOW`]
//! 3 s, [`ALL_RED`] 2 s, each junction's cycle offset by a draw from the
//! seed; each light's pole, head and lamps as solids to draw (the lamps
//! change with the state). [`Lights::new`] allocates; [`Lights::update`]
//! and [`Lights::state`] allocate nothing, read no clock (time is their
//! argument) and never panic.

use crate::classes::{Class, LightState};
use crate::draw::{Draw, stream};
use crate::render::Solid;
use crate::town::{LANE_HALF, NodeKind, SIDEWALK_WIDTH, Town};

/// Green, yellow and all-red times of a light's cycle, s.
pub const GREEN: f64 = 10.0;
/// Yellow, s.
pub const YELLOW: f64 = 3.0;
/// All red, between the two axes' greens, s.
pub const ALL_RED: f64 = 2.0;
/// A whole cycle, s.
pub const CYCLE: f64 = 2.0 * (GREEN + YELLOW + ALL_RED);

/// The traffic lights of a town: one per lane that runs into a junction.
#[derive(Debug, Clone)]
pub struct Lights {
    /// Per lane: `Some((junction offset, along x))` when it ends at a
    /// junction.
    lanes: Vec<Option<(f64, bool)>>,
    /// The poles, heads and lamps, as drawn (lamps change with the state).
    solids: Vec<Solid>,
    /// Per solid: the lane whose light it shows, and whether it is the
    /// red, yellow or green lamp (`None`: pole or head).
    roles: Vec<(usize, Option<LightState>)>,
}

impl Lights {
    /// The lights of `town`, their cycles offset by draws from `seed`.
    pub fn new(town: &Town, seed: u64) -> Lights {
        let mut draw = Draw::new(seed, stream::LIGHTS);
        let offsets: Vec<f64> = town
            .nodes
            .iter()
            .map(|_| draw.uniform(0.0, CYCLE))
            .collect();
        let mut lanes = Vec::with_capacity(town.lanes.len());
        let mut solids = Vec::new();
        let mut roles = Vec::new();
        for (i, lane) in town.lanes.iter().enumerate() {
            if town.nodes[lane.to].kind != NodeKind::Junction {
                lanes.push(None);
                continue;
            }
            let (end, heading) = lane.piece.at(lane.piece.length());
            let along_x = heading.cos().abs() > 0.5;
            lanes.push(Some((offsets[lane.to], along_x)));
            // The pole on the right-hand sidewalk by the stop line, its head
            // over the kerb, its lamps facing the traffic that comes.
            let (dx, dy) = (heading.cos(), heading.sin());
            let (rx, ry) = (dy, -dx);
            let out = LANE_HALF + 1.0 + SIDEWALK_WIDTH / 2.0;
            let pole = [end[0] + rx * out, end[1] + ry * out];
            let head = [end[0] + rx * (out - 0.6), end[1] + ry * (out - 0.6)];
            let pole_solid = Solid {
                centre: pole,
                yaw: heading,
                half: [0.08, 0.08],
                z: [0.0, 4.2],
                class: Class::Pole,
                colour: [90, 92, 96],
                light: LightState::NotALight,
                glow: false,
            };
            solids.push(pole_solid);
            roles.push((i, None));
            solids.push(Solid {
                centre: head,
                yaw: heading,
                half: [0.18, 0.2],
                z: [3.1, 4.2],
                class: Class::TrafficSign,
                colour: [34, 34, 30],
                light: LightState::Red,
                glow: false,
            });
            roles.push((i, None));
            for (k, lamp) in [LightState::Red, LightState::Yellow, LightState::Green]
                .into_iter()
                .enumerate()
            {
                let top = 4.05 - 0.35 * k as f64;
                solids.push(Solid {
                    // On the face toward the traffic (behind the head along
                    // the lane's heading is toward the cars).
                    centre: [head[0] - dx * 0.2, head[1] - dy * 0.2],
                    yaw: heading,
                    half: [0.02, 0.12],
                    z: [top - 0.25, top],
                    class: Class::TrafficSign,
                    colour: [40, 40, 40],
                    light: LightState::Red,
                    glow: false,
                });
                roles.push((i, Some(lamp)));
            }
        }
        let mut l = Lights {
            lanes,
            solids,
            roles,
        };
        l.update(0.0);
        l
    }

    /// The state of the light at the end of `lane` at time `t`, s; `None`
    /// for a lane that does not end at a junction.
    pub fn state(&self, lane: usize, t: f64) -> Option<LightState> {
        let (offset, along_x) = (*self.lanes.get(lane)?)?;
        let mut p = (t + offset).rem_euclid(CYCLE);
        if !along_x {
            p = (p + CYCLE / 2.0).rem_euclid(CYCLE);
        }
        Some(if p < GREEN {
            LightState::Green
        } else if p < GREEN + YELLOW {
            LightState::Yellow
        } else {
            LightState::Red
        })
    }

    /// Set every head's and lamp's look to the states at `t`.
    pub fn update(&mut self, t: f64) {
        for k in 0..self.solids.len() {
            let (lane, lamp) = self.roles[k];
            let state = self.state(lane, t).unwrap_or(LightState::NotALight);
            let s = &mut self.solids[k];
            if s.class == Class::Pole {
                continue;
            }
            s.light = state;
            if let Some(lamp) = lamp {
                let on = lamp == state;
                s.glow = on;
                s.colour = match (lamp, on) {
                    (LightState::Red, true) => [255, 40, 30],
                    (LightState::Yellow, true) => [255, 200, 30],
                    (LightState::Green, true) => [40, 255, 90],
                    _ => [40, 40, 40],
                };
            }
        }
    }

    /// The poles, heads and lamps to draw.
    pub fn solids(&self) -> &[Solid] {
        &self.solids
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::town::TownId;

    fn town() -> Town {
        Town::build(TownId::Town01, 1).unwrap()
    }

    #[test]
    fn each_junctions_two_axes_alternate_and_never_both_show_green() {
        let t = town();
        let l = Lights::new(&t, 4);
        for (n, node) in t.nodes.iter().enumerate() {
            if node.kind != NodeKind::Junction {
                continue;
            }
            let into: Vec<usize> = (0..t.lanes.len()).filter(|&i| t.lanes[i].to == n).collect();
            let mut greens = 0;
            for step in 0..(CYCLE * 10.0) as usize {
                let time = step as f64 / 10.0;
                let states: Vec<(bool, LightState)> = into
                    .iter()
                    .map(|&i| {
                        let (_, h) = t.lanes[i].piece.at(0.0);
                        (h.cos().abs() > 0.5, l.state(i, time).unwrap())
                    })
                    .collect();
                let x_moving = states.iter().any(|&(x, s)| x && s != LightState::Red);
                let y_moving = states.iter().any(|&(x, s)| !x && s != LightState::Red);
                assert!(!(x_moving && y_moving), "node {n} at {time} s: {states:?}");
                greens += states.iter().filter(|s| s.1 == LightState::Green).count();
            }
            assert!(greens > 0);
        }
        // A lane into a curve has no light.
        let to_curve = (0..t.lanes.len())
            .find(|&i| t.nodes[t.lanes[i].to].kind == NodeKind::Curve)
            .unwrap();
        assert_eq!(l.state(to_curve, 0.0), None);
    }
}
