//! statedrive's CAN interface (`can-dbc/`): the vehicle's DBC and the codec
//! that every other part of the runtime uses to read and write CAN frames.
//!
//! This crate depends on nothing in the workspace. The layers, in order:
//!
//! - [`database`]: a DBC parsed once at start (the `can-dbc` crate; UTF-8
//!   or Windows-1252) into fixed layouts; a message the codec cannot honour
//!   is left out with its reason, naming the message and signal, and the
//!   rest of the file loads;
//! - [`frame`]: classic and CAN FD frames by value;
//! - [`layout`]: decode and encode without allocating (Intel and Motorola,
//!   signed and unsigned, 1 to 64 bits, floats, factor and offset, value
//!   tables, simple multiplexing, payloads up to CAN FD's 64 bytes), one
//!   rounding rule, clamping that never wraps;
//! - [`e2e`]: counters and the checksum schemes of real vehicle families
//!   (AUTOSAR E2E P1, Toyota, Honda, VW MQB, Hyundai / Kia, Subaru, Tesla,
//!   Chrysler…), chosen per message, generated on transmit and checked on
//!   receive, rejected frames counted by reason;
//! - [`candump`]: the `candump -l` log format, classic and CAN FD, read and
//!   written losslessly;
//! - [`mapping`]: the runtime's logical signals bound to any DBC by a TOML
//!   file, with unit conversion, each message's end-to-end scheme and the
//!   vehicle's engage inputs;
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
