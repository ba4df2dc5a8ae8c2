//! The edges: everything that touches the outside world or the process.
//!
//! [`can`] turns received CAN frames into the control core's checked inputs
//! (the RX-check table) and guarded commands into frames (the TX encoder);
//! [`bus`] is the CAN backend (SocketCAN, the receive thread and its fixed
//! queue); [`camera`] the frame sources, [`v4l2`] the V4L2 capture device
//! under one of them and [`pixels`] the camera pixel formats' conversion to
//! RGB24, [`frame`] the limits every frame shares (sides, bytes, rate);
//! [`carla100`] recorded CARLA100 drives for replay; [`rt`] the
//! real-time set-up and [`heap`] the fixed TLSF heap (with `v4l2`, the
//! modules allowed `unsafe`).
//!
//! This layer builds on the model and the control core and never on the
//! loop ([`crate::runtime`]). `can` is pure (time passed in, no allocation
//! per frame); the others do I/O, at start or on their own threads, and
//! report failures as values, never as panics.

pub mod bus;
pub mod camera;
pub mod can;
pub mod carla100;
pub mod frame;
pub mod heap;
pub mod pixels;
pub mod rt;
pub mod v4l2;
