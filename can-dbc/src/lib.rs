//! statedrive's CAN interface (`can-dbc/`): the vehicle's DBC file and the codec
//! that every other part of the runtime uses to read and write CAN frames.
//!
//! This crate depends on nothing in the workspace. Its contract (DESIGN.md,
//! "CAN"): parse a DBC once at start into fixed signal layouts, then decode
//! and encode without allocating; counters and checksums checked on receive
//! and generated on transmit; the candump log format for recording and
//! replay. It must never allocate on the tick, read a clock or do I/O, and
//! it never panics on any input.
//!
//! Status: the codec arrives with issue 4; this crate holds its place in the
//! workspace so the crate map and dependency rules are fixed from the start.
#![deny(missing_docs)]
#![forbid(unsafe_code)]
