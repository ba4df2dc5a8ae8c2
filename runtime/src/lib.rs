//! statedrive's vehicle runtime: load a model bundle, run the agent of
//! "Addressing Limitations of State-Aware Imitation Learning for Autonomous
//! Driving" on CPU at camera rate, in fixed memory.
//!
//! The modules, in the order a frame meets them:
//!
//! - [`contract`]: the fixed sizes, commands and part I/O shared with the
//!   exporter (pure data);
//! - [`manifest`]: `manifest.json` parsed and validated (pure);
//! - [`bundle`]: files read, hashed, their ONNX I/O checked, tract plans made
//!   (start-up only);
//! - [`preprocess`]: camera frame → model input (allocation-free per frame);
//! - [`policy`]: the [`policy::Policy`] trait and its data types;
//! - [`tract_policy`]: the tract backend;
//! - [`config`]: the vehicle config (limits, timeouts, guard settings);
//! - [`guard`]: the coherency guard and its state machine, the only maker
//!   of the [`guard::SafeCommand`] the TX path accepts;
//! - [`can_io`]: the CAN RX store (checked, newest value per signal with its
//!   time) and the TX encoder;
//! - [`clock`]: embedded-time clocks (monotonic, manual);
//! - [`bus`]: CAN backends for the live loop (SocketCAN, a fake for tests),
//!   the receive thread and its fixed-capacity queue;
//! - [`rt`]: real-time set-up (mlockall, SCHED_FIFO, affinity, denormals,
//!   shutdown signals) and [`heap`], the fixed TLSF heap: the two modules
//!   allowed `unsafe`;
//! - [`camera`]: camera frame sources (raw RGB24 streams, PNG folders,
//!   episodes), newest frame wins;
//! - [`control`]: the control core, `Controller::step(&rx, &input, now)`;
//! - [`episode`]: recorded CARLA100 drives for `statedrive replay`;
//! - [`sim`]: a vehicle simulator, the other end of the bus in HIL tests.
//!
//! `bundle` and `tract_policy` need the default `tract` feature; the rest is
//! pure and builds without it (the fuzz targets do).
//!
//! Nothing in this crate panics on bad input: a bundle, frame or engine
//! failure is an error value that names the file or field. After start-up,
//! a policy step allocates nothing in this crate's code.
#![deny(missing_docs)]
#![deny(unsafe_code)]

#[cfg(feature = "tract")]
pub mod bundle;
pub mod bus;
pub mod camera;
pub mod can_io;
pub mod clock;
pub mod config;
pub mod contract;
pub mod control;
pub mod episode;
pub mod guard;
pub mod heap;
pub mod manifest;
pub mod policy;
pub mod preprocess;
pub mod rt;
pub mod sim;
#[cfg(feature = "tract")]
pub mod tract_policy;
