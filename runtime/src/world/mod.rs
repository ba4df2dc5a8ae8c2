//! The closed-loop harness (feature `world`): the runtime driving the
//! world of the `statedrive-world` crate, whose modules are re-exported
//! here under their own names (`world::town`, `world::render`, …) so that
//! one path names each. The world knows nothing of the runtime; this
//! module is where the two meet:
//!
//! - [`drive`]: one episode in lockstep through a [`crate::Runtime`] (the
//!   camera, CAN both ways, the guard), the score, the oracle policies;
//! - [`benchmark`]: the suites (NoCrash's form), their episodes and tables;
//! - [`results`] and [`writer`]: an episode folder read and written;
//! - [`collect`]: training data from the expert (CARLA100's form);
//! - [`survey`]: the world's own statistics;
//! - [`pictures`]: the scene and gallery pictures of `world show` and
//!   `world gallery`.

pub use statedrive_world::{
    camera, classes, draw, episode, expert, lights, map, render, town, traffic, vehicle, weather,
};

pub mod benchmark;
pub mod collect;
pub mod drive;
pub mod pictures;
pub mod results;
pub mod survey;
pub mod writer;
