//! The driving world (feature `world`): what a car's cameras see from any
//! pose, for data collection, the closed-loop benchmark and the HIL
//! simulator's camera, one implementation for all three.
//!
//! Built so far: [`camera`], the camera rig of CARLA100's data collector
//! (mount, field of view, projection and its inverse) on nalgebra's
//! isometries; [`classes`], CARLA 0.8's segmentation tags; and [`map`], a
//! town's ground as a top-down raster with the renderer's ground pass.
//! Towns, agents, the expert and the rest of the renderer build on them.
//!
//! Frames, everywhere in this module (all right-handed, metres, radians):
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

pub mod camera;
pub mod classes;
pub mod map;
