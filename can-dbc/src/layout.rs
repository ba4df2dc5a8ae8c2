//! Fixed signal layouts and the allocation-free codec: raw bits in and out
//! of a payload, physical values, the rounding and clamping rules.
//!
//! Owns [`SignalLayout`] and [`MessageLayout`], built once at start from a DBC
//! ([`crate::database`]), and every per-frame operation on them: extracting
//! and inserting raw values (Intel and Motorola byte order, 1 to 64 bits,
//! signed or unsigned, IEEE float and double), factor and offset, value
//! tables, simple multiplexing. Nothing here allocates, reads a clock, does
//! I/O or panics: a payload of the wrong length or a non-finite value is an
//! error value.
//!
//! Rules:
//! - **Rounding** (encode): `raw = floor((value − offset) / factor + 0.5)`,
//!   round half up, as opendbc's packer. (cantools uses Python's `round`,
//!   half to even; the two differ only on exact halves.)
//! - **Clamping** (encode): a value outside the signal's `[min, max]` (when
//!   the DBC gives a range, i.e. `min < max`) is clamped to it, then the raw
//!   value is clamped to what the bits can hold (for an IEEE float or
//!   double signal: ±`f32::MAX` / ±`f64::MAX`, never an infinity); either is
//!   reported as [`Clamp::Low`] or [`Clamp::High`]. Nothing ever wraps. NaN
//!   and infinities are refused ([`CodecError::NonFinite`]), never encoded.
//! - **Multiplexing**, simple and extended (`SG_MUL_VAL_`, as cantools reads
//!   it): a multiplexed signal has a condition, its switch signal and the
//!   raw values (inclusive ranges) that switch must hold; a switch may itself
//!   be multiplexed (cascaded multiplexors), and several may be independent.
//!   A signal is present when every switch up its chain is present and holds
//!   a value of its condition; otherwise it decodes to `None`.

use core::fmt;

/// Largest classic CAN payload.
pub const MAX_DLC: usize = 8;

/// Largest CAN FD payload: the codec handles messages of every FD length
/// up to this ([`crate::frame::FD_LENGTHS`]).
pub const MAX_PAYLOAD: usize = 64;

/// Bit numbering and byte order of a signal.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ByteOrder {
    /// Little endian: the start bit is the least significant bit.
    Intel,
    /// Big endian: the start bit is the most significant bit, in the DBC's
    /// sawtooth numbering (bit 7 of byte 0 is 7, bit 0 of byte 1 is 8).
    Motorola,
}

/// How the raw bits are interpreted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ValueKind {
    /// Unsigned integer.
    Unsigned,
    /// Two's complement signed integer.
    Signed,
    /// IEEE 754 single (32 bits).
    Float32,
    /// IEEE 754 double (64 bits).
    Float64,
}

/// A signal's place in a multiplexed message, as the DBC's `SG_` line
/// marks it (`M`, `m3`, `m3M`); which switch and values decide its presence
/// is its [`MuxCondition`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Multiplex {
    /// Always present.
    Plain,
    /// A multiplexor (a switch: selects which multiplexed signals are present).
    Multiplexor,
    /// Multiplexed: present when its switch holds this value (or, with
    /// `SG_MUL_VAL_`, one of its condition's ranges).
    Multiplexed(u64),
    /// Both (`m3M`): a switch that is itself multiplexed (cascaded).
    MultiplexedMultiplexor(u64),
}

impl Multiplex {
    /// Whether the signal is a switch.
    pub const fn is_switch(self) -> bool {
        matches!(
            self,
            Multiplex::Multiplexor | Multiplex::MultiplexedMultiplexor(_)
        )
    }
}

/// When a multiplexed signal is present: its switch holds one of these raw
/// values.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MuxCondition {
    /// Index of the switch signal in the message.
    pub switch: usize,
    /// Inclusive raw-value ranges (`SG_MUL_VAL_`'s `1-1, 3-5`; a simple
    /// `m3` is `3-3`).
    pub ranges: Vec<(u64, u64)>,
}

impl MuxCondition {
    /// Whether `raw` is one of the condition's values.
    pub fn holds(&self, raw: u64) -> bool {
        self.ranges.iter().any(|&(lo, hi)| lo <= raw && raw <= hi)
    }
}

/// What a signal is for, beyond carrying a value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// A value.
    Data,
    /// The message counter (a name ending in `counter`, any case).
    Counter,
    /// The message checksum (a name ending in `checksum` or `crc`, any case).
    Checksum,
}

/// Whether an encoded value had to be clamped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Clamp {
    /// Encoded as given (up to rounding).
    None,
    /// Clamped up to the minimum.
    Low,
    /// Clamped down to the maximum.
    High,
}

/// The first clamp of an encode is the one reported.
fn merge(first: Clamp, then: Clamp) -> Clamp {
    if first == Clamp::None { then } else { first }
}

/// A codec failure on one frame or value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CodecError {
    /// The payload is not as long as the message (its DLC).
    WrongLength {
        /// Bytes the message has.
        expected: usize,
        /// Bytes given.
        got: usize,
    },
    /// A value to encode is NaN or infinite.
    NonFinite,
}

impl fmt::Display for CodecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CodecError::WrongLength { expected, got } => {
                write!(f, "payload has {got} bytes, the message has {expected}")
            }
            CodecError::NonFinite => f.write_str("value is not finite"),
        }
    }
}

impl std::error::Error for CodecError {}

/// One signal, with everything needed to decode and encode it.
#[derive(Debug, Clone, PartialEq)]
pub struct SignalLayout {
    /// Name in the DBC.
    pub name: String,
    /// DBC start bit.
    pub start_bit: u16,
    /// Width in bits, 1 to 64.
    pub size: u8,
    /// Byte order.
    pub byte_order: ByteOrder,
    /// Interpretation of the raw bits.
    pub kind: ValueKind,
    /// physical = raw × factor + offset.
    pub factor: f64,
    /// physical = raw × factor + offset.
    pub offset: f64,
    /// Physical minimum (meaningful when `min < max`).
    pub min: f64,
    /// Physical maximum.
    pub max: f64,
    /// Unit text.
    pub unit: String,
    /// Multiplexing.
    pub multiplex: Multiplex,
    /// When multiplexed: the switch and values it is present for.
    pub mux: Option<MuxCondition>,
    /// Counter, checksum or data.
    pub role: Role,
    /// Value table: raw value → label.
    pub values: Vec<(i64, String)>,
}

/// Payload bit `pos` (Intel numbering: byte `pos / 8`, bit `pos % 8`).
#[inline]
fn get_bit(data: &[u8], pos: usize) -> u64 {
    u64::from((data[pos / 8] >> (pos % 8)) & 1)
}

#[inline]
fn set_bit(data: &mut [u8], pos: usize, bit: u64) {
    let mask = 1u8 << (pos % 8);
    if bit & 1 == 1 {
        data[pos / 8] |= mask;
    } else {
        data[pos / 8] &= !mask;
    }
}

/// The next, less significant bit position of a Motorola signal.
#[inline]
fn motorola_next(pos: usize) -> usize {
    if pos.is_multiple_of(8) {
        pos + 15
    } else {
        pos - 1
    }
}

impl SignalLayout {
    /// Every payload bit position the signal occupies, most significant
    /// first for Motorola, least significant first for Intel; `None` if a
    /// bit falls outside `len` bytes.
    pub fn bit_positions(&self, len: usize) -> Option<impl Iterator<Item = usize> + '_> {
        let total = len * 8;
        let start = usize::from(self.start_bit);
        let n = usize::from(self.size);
        let ok = match self.byte_order {
            ByteOrder::Intel => start + n <= total,
            ByteOrder::Motorola => {
                let mut pos = start;
                let mut ok = pos < total;
                for _ in 1..n {
                    pos = motorola_next(pos);
                    ok &= pos < total;
                }
                ok
            }
        };
        if !ok || n == 0 {
            return None;
        }
        let order = self.byte_order;
        let mut pos = start;
        Some((0..n).map(move |i| {
            let here = pos;
            if i + 1 < n {
                pos = match order {
                    ByteOrder::Intel => pos + 1,
                    ByteOrder::Motorola => motorola_next(pos),
                };
            }
            here
        }))
    }

    /// The raw bits (right-aligned) from a payload. The payload must hold
    /// the signal (checked once at load for the message's DLC).
    pub fn raw(&self, data: &[u8]) -> u64 {
        let n = usize::from(self.size);
        let Some(bits) = self.bit_positions(data.len()) else {
            return 0;
        };
        let mut raw = 0u64;
        match self.byte_order {
            ByteOrder::Intel => {
                for (i, pos) in bits.enumerate() {
                    raw |= get_bit(data, pos) << i;
                }
            }
            ByteOrder::Motorola => {
                for (i, pos) in bits.enumerate() {
                    raw |= get_bit(data, pos) << (n - 1 - i);
                }
            }
        }
        raw
    }

    /// Write raw bits (the low `size` bits of `raw`) into a payload.
    pub fn put_raw(&self, data: &mut [u8], raw: u64) {
        let n = usize::from(self.size);
        let len = data.len();
        let Some(bits) = self.bit_positions(len) else {
            return;
        };
        // Collect positions first: the iterator borrows self, not data.
        match self.byte_order {
            ByteOrder::Intel => {
                for (i, pos) in bits.enumerate() {
                    set_bit(data, pos, raw >> i);
                }
            }
            ByteOrder::Motorola => {
                for (i, pos) in bits.enumerate() {
                    set_bit(data, pos, raw >> (n - 1 - i));
                }
            }
        }
    }

    fn mask(&self) -> u64 {
        if self.size >= 64 {
            u64::MAX
        } else {
            (1u64 << self.size) - 1
        }
    }

    /// The raw value as a number: sign-extended for signed signals, the
    /// IEEE value for floats.
    pub fn raw_value(&self, raw: u64) -> f64 {
        match self.kind {
            ValueKind::Unsigned => raw as f64,
            ValueKind::Signed => self.signed(raw) as f64,
            ValueKind::Float32 => f64::from(f32::from_bits(raw as u32)),
            ValueKind::Float64 => f64::from_bits(raw),
        }
    }

    /// Sign-extend `size` bits.
    pub fn signed(&self, raw: u64) -> i64 {
        let shift = 64 - u32::from(self.size);
        ((raw << shift) as i64) >> shift
    }

    /// The physical value of raw bits: raw × factor + offset.
    pub fn physical(&self, raw: u64) -> f64 {
        self.raw_value(raw) * self.factor + self.offset
    }

    /// The raw value as an integer (for value tables and counters).
    pub fn raw_int(&self, raw: u64) -> i64 {
        match self.kind {
            ValueKind::Signed => self.signed(raw),
            _ => raw as i64,
        }
    }

    /// The value table's label for raw bits, if any.
    pub fn label(&self, raw: u64) -> Option<&str> {
        let v = self.raw_int(raw);
        self.values
            .iter()
            .find(|(k, _)| *k == v)
            .map(|(_, s)| s.as_str())
    }

    /// Whether the DBC gives this signal a physical range.
    pub fn has_range(&self) -> bool {
        self.min < self.max
    }

    /// The raw bits for a physical value, with the rounding and clamping rules.
    pub fn encode(&self, value: f64) -> Result<(u64, Clamp), CodecError> {
        if !value.is_finite() {
            return Err(CodecError::NonFinite);
        }
        let mut clamp = Clamp::None;
        let mut v = value;
        if self.has_range() {
            if v < self.min {
                v = self.min;
                clamp = Clamp::Low;
            } else if v > self.max {
                v = self.max;
                clamp = Clamp::High;
            }
        }
        let scaled = (v - self.offset) / self.factor;
        // A physical clamp direction turns around with a negative factor.
        let (below, above) = if self.factor > 0.0 {
            (Clamp::Low, Clamp::High)
        } else {
            (Clamp::High, Clamp::Low)
        };
        let raw = match self.kind {
            ValueKind::Float32 | ValueKind::Float64 => {
                // What the IEEE type holds: beyond it the conversion would
                // give an infinity (f32), or the division overflowed (f64).
                let limit = if self.kind == ValueKind::Float32 {
                    f64::from(f32::MAX)
                } else {
                    f64::MAX
                };
                let r = if scaled < -limit {
                    clamp = merge(clamp, below);
                    -limit
                } else if scaled > limit {
                    clamp = merge(clamp, above);
                    limit
                } else if scaled.is_nan() {
                    return Err(CodecError::NonFinite);
                } else {
                    scaled
                };
                if self.kind == ValueKind::Float32 {
                    u64::from((r as f32).to_bits())
                } else {
                    r.to_bits()
                }
            }
            ValueKind::Unsigned | ValueKind::Signed => {
                let (lo, hi) = self.raw_range();
                let r = (scaled + 0.5).floor();
                let r = if r < lo {
                    clamp = merge(clamp, below);
                    lo
                } else if r > hi {
                    clamp = merge(clamp, above);
                    hi
                } else {
                    r
                };
                if self.kind == ValueKind::Signed {
                    (r as i64 as u64) & self.mask()
                } else {
                    (r as u64) & self.mask()
                }
            }
        };
        Ok((raw, clamp))
    }

    /// The smallest and largest raw integer the bits hold (as f64, exact
    /// up to 2^53; beyond that the clamp is to the nearest representable).
    pub fn raw_range(&self) -> (f64, f64) {
        let n = i32::from(self.size);
        match self.kind {
            ValueKind::Signed => (-(2f64.powi(n - 1)), 2f64.powi(n - 1) - 1.0),
            _ => (0.0, 2f64.powi(n) - 1.0),
        }
    }

    /// One step of the physical value (|factor| for integers).
    pub fn resolution(&self) -> f64 {
        self.factor.abs()
    }
}

/// One message: its ID, length, cycle time and signals.
#[derive(Debug, Clone, PartialEq)]
pub struct MessageLayout {
    /// CAN ID (29-bit when `extended`).
    pub id: u32,
    /// Whether the ID is a 29-bit extended ID.
    pub extended: bool,
    /// Name in the DBC.
    pub name: String,
    /// Payload length in bytes, 0 to 8 for classic CAN, one of the FD
    /// lengths up to 64 for CAN FD.
    pub dlc: u8,
    /// A CAN FD message: longer than 8 bytes, or declared FD by the DBC
    /// (`VFrameFormat` `StandardCAN_FD` / `ExtendedCAN_FD`).
    pub fd: bool,
    /// Sent with the FD bit-rate switch (`CANFD_BRS` 1; FD messages only).
    pub brs: bool,
    /// `GenMsgCycleTime` in ms, if the DBC gives one.
    pub cycle_time_ms: Option<u32>,
    /// Signals in DBC order.
    pub signals: Vec<SignalLayout>,
    /// Index of the multiplexor signal (the first switch that is not itself
    /// multiplexed).
    pub multiplexor: Option<usize>,
    /// Index of the counter signal.
    pub counter: Option<usize>,
    /// Index of the checksum signal (a whole byte).
    pub checksum: Option<usize>,
}

/// The cycle time of a message whose DBC gives none (no `GenMsgCycleTime`
/// for it and no default), ms: the period used for its schedule and its
/// timeout.
pub const DEFAULT_CYCLE_MS: u32 = 100;

impl MessageLayout {
    /// The message's period in µs: its `GenMsgCycleTime`, or
    /// [`DEFAULT_CYCLE_MS`] when the DBC gives none.
    pub fn period_us(&self) -> u64 {
        u64::from(self.cycle_time_ms.unwrap_or(DEFAULT_CYCLE_MS)) * 1000
    }

    /// The index of the signal named `name`.
    pub fn signal_index(&self, name: &str) -> Option<usize> {
        self.signals.iter().position(|s| s.name == name)
    }

    fn check_len(&self, data: &[u8]) -> Result<(), CodecError> {
        if data.len() != usize::from(self.dlc) {
            return Err(CodecError::WrongLength {
                expected: usize::from(self.dlc),
                got: data.len(),
            });
        }
        Ok(())
    }

    /// Whether signal `i` is present in this payload: every switch up its
    /// chain holds a value of the condition below it (the loader refused
    /// cycles; a chain longer than the message is taken as absent).
    pub fn is_present(&self, i: usize, data: &[u8]) -> bool {
        let mut at = i;
        for _ in 0..=self.signals.len() {
            let Some(s) = self.signals.get(at) else {
                return false;
            };
            let Some(c) = &s.mux else {
                return true;
            };
            let Some(switch) = self.signals.get(c.switch) else {
                return false;
            };
            if !c.holds(switch.raw(data)) {
                return false;
            }
            at = c.switch;
        }
        false
    }

    /// Set every switch up signal `i`'s chain to the first value of its
    /// condition, so that `i` is present (what an encoder of that page
    /// does); a payload of the wrong length is an error.
    pub fn select(&self, i: usize, data: &mut [u8]) -> Result<(), CodecError> {
        self.check_len(data)?;
        let mut at = i;
        for _ in 0..=self.signals.len() {
            let Some(c) = self.signals.get(at).and_then(|s| s.mux.as_ref()) else {
                return Ok(());
            };
            if let (Some(switch), Some(&(lo, _))) = (self.signals.get(c.switch), c.ranges.first()) {
                switch.put_raw(data, lo);
            }
            at = c.switch;
        }
        Ok(())
    }

    /// Physical value of signal `i`, or `None` when multiplexed out.
    pub fn decode_signal(&self, i: usize, data: &[u8]) -> Result<Option<f64>, CodecError> {
        self.check_len(data)?;
        if i >= self.signals.len() || !self.is_present(i, data) {
            return Ok(None);
        }
        Ok(Some(self.signals[i].physical(self.signals[i].raw(data))))
    }

    /// Decode every signal into `out` (one slot per signal, `None` when
    /// multiplexed out). `out` shorter than the signal list is filled as far
    /// as it goes.
    pub fn decode(&self, data: &[u8], out: &mut [Option<f64>]) -> Result<(), CodecError> {
        self.check_len(data)?;
        for (i, slot) in out.iter_mut().enumerate().take(self.signals.len()) {
            *slot = if self.is_present(i, data) {
                Some(self.signals[i].physical(self.signals[i].raw(data)))
            } else {
                None
            };
        }
        Ok(())
    }

    /// Encode one physical value into a payload of this message's length.
    pub fn encode_signal(
        &self,
        data: &mut [u8],
        i: usize,
        value: f64,
    ) -> Result<Clamp, CodecError> {
        self.check_len(data)?;
        let Some(s) = self.signals.get(i) else {
            return Ok(Clamp::None);
        };
        let (raw, clamp) = s.encode(value)?;
        s.put_raw(data, raw);
        Ok(clamp)
    }
}
