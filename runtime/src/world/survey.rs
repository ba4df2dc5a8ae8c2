//! The expert's survey: many routes in a town and density, driven by the
//! expert without noise, and what happened on them.
//!
//! Owns [`Survey`] (the counts: routes, goals reached, timeouts, routes
//! with a collision by kind, red lights crossed, distance and time driven,
//! and each route that failed, by what and where: [`Failure`]) and
//! [`survey`], which drives them. Routes are drawn as data collection
//! draws them (at least 150 m), each with NoCrash's timeout (the route at
//! 5 km/h plus 20 s) and its own traffic, all from the seed; the ego car
//! steps at 10 Hz and nothing is rendered. The verdict the issue asks for
//! is that every count of a collision and of a red light crossed is zero.
//! Pure computation; allocates per route; never panics.

use crate::world::draw::{Draw, stream};
use crate::world::episode::{Episode, draw_route};
use crate::world::expert::Expert;
use crate::world::render::buildings;
use crate::world::town::{Town, TownError, TownId};
use crate::world::traffic::Density;

/// A route that did not reach its goal cleanly.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Failure {
    /// The route's number in the survey (0-based).
    pub route: usize,
    /// `timeout`, `vehicle`, `pedestrian`, `other` (a collision's kind) or
    /// `red light`: the first that happened.
    pub what: &'static str,
    /// Where the car was then, m.
    pub at: [f64; 2],
    /// When, s.
    pub time: f64,
}

/// What happened on a survey's routes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Survey {
    /// Routes driven.
    pub routes: usize,
    /// Routes that reached their goal.
    pub goals: usize,
    /// Routes that ran out of time.
    pub timeouts: usize,
    /// Routes with a collision with a vehicle.
    pub vehicle_collisions: usize,
    /// With a pedestrian.
    pub pedestrian_collisions: usize,
    /// With anything else.
    pub other_collisions: usize,
    /// Red lights crossed, all routes.
    pub red_lights: u32,
    /// Distance driven, km.
    pub km: f64,
    /// Simulated time, h.
    pub hours: f64,
    /// Routes on which the car put a wheel off the road (onto a
    /// sidewalk or verge).
    pub offroad_routes: usize,
    /// Its greatest share off the road, 0–1, any route.
    pub offroad_max: f64,
    /// The routes that failed, in order.
    pub failures: Vec<Failure>,
}

/// The shortest route surveyed, m.
pub const MIN_ROUTE: f64 = 150.0;

/// Drive `routes` routes in `town` with `density`'s traffic, from `seed`.
pub fn survey(
    town: TownId,
    density: Density,
    routes: usize,
    seed: u64,
) -> Result<Survey, TownError> {
    let t = Town::build(town, seed)?;
    let statics = buildings(&t);
    let (vehicles, pedestrians) = density.counts(town);
    let mut draw = Draw::new(seed, stream::ROUTES);
    let mut s = Survey::default();
    for k in 0..routes {
        let Some(route) = draw_route(&t, &mut draw, MIN_ROUTE) else {
            break;
        };
        let length = route.length(&t);
        let timeout = length / (5.0 / 3.6) + 20.0;
        let mut ep = Episode::new(
            &t,
            route,
            vehicles,
            pedestrians,
            seed ^ (k as u64 + 1) << 24,
            &statics,
        );
        let mut driven = 0.0;
        let mut failure = None;
        let mut offroad: f64 = 0.0;
        while !ep.at_goal() && ep.time < timeout && !ep.measurements.collided() {
            let d = Expert.decide(&ep);
            let before = [ep.ego.pose.x, ep.ego.pose.y];
            let red = ep.measurements.red_lights;
            ep.step(&d.control, 0.1);
            driven += (ep.ego.pose.x - before[0]).hypot(ep.ego.pose.y - before[1]);
            offroad = offroad.max(ep.measurements.intersection_offroad);
            if ep.measurements.red_lights > red && failure.is_none() {
                failure = Some(Failure {
                    route: k,
                    what: "red light",
                    at: [ep.ego.pose.x, ep.ego.pose.y],
                    time: ep.time,
                });
            }
        }
        let m = ep.measurements;
        let end = m
            .collision_kind()
            .or((!ep.at_goal()).then_some("timeout"))
            .map(|what| Failure {
                route: k,
                what,
                at: [ep.ego.pose.x, ep.ego.pose.y],
                time: ep.time,
            });
        s.failures.extend(failure.or(end));
        s.routes += 1;
        s.goals += usize::from(ep.at_goal());
        s.timeouts += usize::from(!ep.at_goal() && !m.collided());
        s.vehicle_collisions += usize::from(m.collision_vehicles > 0.0);
        s.pedestrian_collisions += usize::from(m.collision_pedestrians > 0.0);
        s.other_collisions += usize::from(m.collision_other > 0.0);
        s.red_lights += m.red_lights;
        s.offroad_routes += usize::from(offroad > 0.0);
        s.offroad_max = s.offroad_max.max(offroad);
        s.km += driven / 1000.0;
        s.hours += ep.time / 3600.0;
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_expert_reaches_its_goals_without_collisions_or_red_lights() {
        for (town, density) in [
            (TownId::Town02, Density::Regular),
            (TownId::Town01, Density::Empty),
        ] {
            let s = survey(town, density, 3, 2).unwrap();
            assert_eq!(s.routes, 3);
            assert_eq!(
                (
                    s.vehicle_collisions,
                    s.pedestrian_collisions,
                    s.other_collisions,
                    s.red_lights
                ),
                (0, 0, 0, 0),
                "{town:?} {density:?}: {s:?}"
            );
            assert_eq!(s.goals, 3, "{town:?} {density:?}: {s:?}");
            assert_eq!(s.offroad_routes, 0, "kept to the road: {s:?}");
            assert!(s.failures.is_empty(), "{s:?}");
            assert!(s.km > 0.4);
        }
    }
}
