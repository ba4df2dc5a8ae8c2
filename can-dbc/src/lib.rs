//! statedrive's CAN interface (`can-dbc/`): the vehicle's DBC and the codec
//! that every other part of the runtime uses to read and write CAN frames.
//!
//! This crate depends on nothing in the workspace. The layers, in order:
//!
//! - [`database`]: a DBC parsed once at start (the `can-dbc` crate) into
//!   fixed layouts; everything the codec cannot honour is refused there,
//!   naming the message and signal;
//! - [`layout`]: decode and encode without allocating (Intel and Motorola,
//!   signed and unsigned, 1 to 64 bits, floats, factor and offset, value
//!   tables, simple multiplexing), one rounding rule, clamping that never wraps;
//! - [`e2e`]: counters and CRC-8 checksums, generated on transmit and checked
//!   on receive, rejected frames counted by reason;
//! - [`candump`]: the `candump -l` log format, read and written losslessly;
//! - [`mapping`]: the runtime's logical signals bound to any DBC by a TOML
//!   file, with unit conversion;
//! - [`vehicle`]: the vehicle's side of the interface, the frames it sends
//!   the runtime at their cycle times (replay, the HIL simulator, tests).
//!
//! After loading, nothing here allocates, reads a clock or does I/O, and no
//! input makes it panic: a bad frame is an error value and the codec goes on.
#![deny(missing_docs)]
#![forbid(unsafe_code)]

pub mod candump;
pub mod database;
pub mod e2e;
pub mod frame;
pub mod layout;
pub mod mapping;
pub mod vehicle;

/// The default vehicle interface, `can-dbc/statedrive.dbc`, embedded.
pub const STATEDRIVE_DBC: &str = include_str!("../statedrive.dbc");
/// The mapping of the runtime's signals onto it, `can-dbc/mappings/statedrive.toml`.
pub const STATEDRIVE_MAPPING: &str = include_str!("../mappings/statedrive.toml");
