//! statedrive's vehicle runtime: load a model bundle, run the agent of
//! "Addressing Limitations of State-Aware Imitation Learning for Autonomous
//! Driving" on CPU at camera rate, in fixed memory.
//!
//! The layers, each folder importing only from the ones above it:
//!
//! - [`model`]: what a bundle is and how a frame becomes the policy's
//!   outputs (the contract, the manifest, the bundle's checks and tract
//!   plans, preprocessing, the [`model::policy::Policy`] trait, the tract
//!   backend);
//! - [`control`]: the pure control core, `Controller::step(&inputs, &tick,
//!   now)`, with the coherency guard (the only maker of the
//!   [`control::guard::SafeCommand`] the TX path accepts), the vehicle
//!   config and the clocks;
//! - [`io`]: the edges: CAN frames to checked inputs and guarded commands to
//!   frames ([`io::can`]), the SocketCAN backend, camera sources, recorded
//!   episodes, real-time set-up and the fixed heap;
//! - [`runtime`]: the loop, [`Runtime`], driven by a caller's clock
//!   (`poll(clock)` / `poll_at()`), which every binary and test drives;
//! - [`driver`]: the one outer loop around it: the fault policy (a failed
//!   camera, a troubled bus to the guard's faults), the engage policy, the
//!   guard's tally, and the lockstep loop replay and the closed loop run;
//! - [`explain`]: the attention maps drawn on the camera frame (off the
//!   tick, from a copy);
//! - [`replay`]: a recorded episode as the lockstep loop's vehicle side,
//!   its CAN log, telemetry and summary;
//! - [`files`]: the one way a command reads a file it was given (regular
//!   files only, the size checked first, never blocking on a FIFO);
//! - [`world`] (feature `world`, not in the vehicle binary): the
//!   closed-loop harness, the runtime driving the world of the
//!   `statedrive-world` crate (towns, traffic, the renderer, the expert:
//!   below this crate, and re-exported here) through its real camera and
//!   CAN paths (the closed loop, the benchmark, data collection);
//! - [`sim`] (feature `sim`, not in the vehicle binary): the vehicle
//!   simulator of the HIL tests and the test doubles.
//!
//! `model::bundle` and `model::tract_policy` need the default `tract`
//! feature; the rest is pure and builds without it (the fuzz targets do).
//!
//! Nothing in this crate panics on bad input: a bundle, frame or engine
//! failure is an error value that names the file or field. After start-up,
//! a tick allocates nothing in this crate's code.
#![deny(missing_docs)]
#![deny(unsafe_code)]

pub mod control;
pub mod driver;
pub mod explain;
pub mod files;
pub mod io;
pub mod model;
pub mod replay;
pub mod runtime;
#[cfg(feature = "sim")]
pub mod sim;
#[cfg(feature = "world")]
pub mod world;

pub use runtime::Runtime;
