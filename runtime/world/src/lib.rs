//! statedrive's driving world: what a car's cameras see from any pose,
//! for data collection, the closed-loop benchmark and the HIL simulator's
//! camera, one implementation for all three. A crate of its own below the
//! runtime: it imports nothing of statedrive's model, control, I/O or
//! `Runtime` (Cargo enforces it: it depends on no workspace crate), and the
//! harness that puts the runtime in this world (`statedrive::world`: the
//! closed loop, the benchmark, collection) sits above both.
//!
//! The layers, in order: [`camera`] (CARLA100's camera rig on nalgebra's
//! isometries: mount, field of view, projection and its inverse);
//! [`classes`] (CARLA 0.8's segmentation tags); [`draw`] (seeded random
//! streams); [`map`] (a town's ground as a top-down raster of surfaces);
//! [`town`] (the road graph, lanes, junction connectors and buildings of
//! the two towns, painted into a map); [`weather`] (CARLA's presets);
//! [`render`] (RGB, segmentation and light state of a camera's view);
//! [`vehicle`] (the ego car's kinematic bicycle model); [`lights`] (the
//! traffic lights); [`traffic`] (the other vehicles and the pedestrians); [`episode`] (one
//! route driven through the traffic, step by step, and what it measures);
//! [`expert`] (the labelling driver: controls and speed factors).
//!
//! Frames, everywhere in this crate (all right-handed, metres, radians):
//! - **world**: `x`, `y` on the ground, `z` up;
//! - **car** (ISO 8855): origin on the ground under the car's reference
//!   point (CARLA's actor location), `x` forward, `y` left, `z` up; a car's
//!   pose is its position on the ground and its yaw, counter-clockwise from
//!   the world's `x`;
//! - **camera** (optical): `x` right, `y` down, `z` along the view.
//!
//! CARLA 0.8 is left-handed (`y` right) and gives angles in degrees, yaw
//! positive to the right and pitch negative down: the conversions are made
//! once, in [`camera::Mount::carla`]. Pure computation: no I/O, no clock,
//! no allocation, never panics.
#![deny(missing_docs)]
#![deny(unsafe_code)]

pub mod camera;
pub mod classes;
pub mod draw;
pub mod episode;
pub mod expert;
pub mod lights;
pub mod map;
pub mod render;
pub mod town;
pub mod traffic;
pub mod vehicle;
pub mod weather;
