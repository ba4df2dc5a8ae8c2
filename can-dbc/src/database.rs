//! A DBC parsed once, at start, into fixed message layouts.
//!
//! Owns the translation from the `can-dbc` crate's AST to [`MessageLayout`]s:
//! IDs, DLCs, cycle times (`GenMsgCycleTime`, message value or default),
//! signals with their byte order, sign, float type (`SIG_VALTYPE_`), range,
//! value table and multiplexing, and the counter and checksum signals, found
//! by name. Everything the codec cannot honour is refused here, with an
//! error naming the message and signal: CAN FD lengths, extended
//! multiplexing, signals outside their message, floats of the wrong width,
//! checksums that are not a whole byte, two messages with one name or ID,
//! two signals with one name, signals whose bits overlap (outside
//! multiplexing: signals of different pages may share bits), a multiplexed
//! signal without a multiplexor. The `GenMsgCycleTime` values honour the
//! attribute's declared range (`BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535`,
//! when `min < max`) and, whatever it declares, the runtime's
//! [`CYCLE_MS_RANGE`] (0 is "not given"); a DBC text longer than
//! [`MAX_DBC_BYTES`] is refused before it is parsed. This module does no
//! I/O: the caller reads the file, with the same limit (never a device or a
//! FIFO read whole). Loading allocates; lookups do not.

use core::ops::RangeInclusive;

use can_dbc::{
    AttributeDefinition, AttributeValue, AttributeValueType, ByteOrder as DbcOrder, Dbc, MessageId,
    MultiplexIndicator, NumericValue, SignalExtendedValueType, ValueDescription, ValueType,
};

use crate::layout::{ByteOrder, MAX_DLC, MessageLayout, Multiplex, Role, SignalLayout, ValueKind};

/// Why a DBC cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DbcError {
    /// The text is not a DBC (the parser's message gives line and column).
    #[error("DBC does not parse: {0}")]
    Parse(String),
    /// The text is longer than the loader takes.
    #[error("DBC is {bytes} bytes, more than the limit of {limit} bytes")]
    TooLarge {
        /// Bytes given (at least: a reader stops one past the limit).
        bytes: usize,
        /// [`MAX_DBC_BYTES`].
        limit: usize,
    },
    /// An attribute's default (`BA_DEF_DEF_`) or definition is unusable.
    #[error("attribute {attribute}: {problem}")]
    Attribute {
        /// Attribute name (`GenMsgCycleTime`).
        attribute: String,
        /// What is wrong.
        problem: String,
    },
    /// A message uses what the codec does not support, or is inconsistent.
    #[error("message {message}: {problem}")]
    Message {
        /// Message name.
        message: String,
        /// What is wrong.
        problem: String,
    },
    /// A signal uses what the codec does not support, or is inconsistent.
    #[error("message {message}, signal {signal}: {problem}")]
    Signal {
        /// Message name.
        message: String,
        /// Signal name.
        signal: String,
        /// What is wrong.
        problem: String,
    },
}

/// Every message of a DBC, as fixed layouts.
#[derive(Debug, Clone, PartialEq)]
pub struct Database {
    messages: Vec<MessageLayout>,
}

fn numeric(v: &NumericValue) -> f64 {
    match *v {
        NumericValue::Uint(u) => u as f64,
        NumericValue::Int(i) => i as f64,
        NumericValue::Double(d) => d,
    }
}

/// The largest DBC text [`Database::parse`] takes, bytes (16 MiB: the
/// largest production DBCs are a few MiB). A caller reading a DBC file reads
/// at most one byte more than this (a device such as `/dev/zero` reports no
/// size, so the size in its metadata cannot be trusted).
pub const MAX_DBC_BYTES: usize = 16 * 1024 * 1024;

/// The cycle times (`GenMsgCycleTime`, ms) the runtime's schedules and
/// timeouts are built for: 1 ms to 10 s. A value of 0 means "not given" (the
/// DBC convention for a message that is not sent periodically) and the
/// message gets [`crate::layout::DEFAULT_CYCLE_MS`].
pub const CYCLE_MS_RANGE: RangeInclusive<u32> = 1..=10_000;

/// The cycle-time attribute.
pub const CYCLE_ATTRIBUTE: &str = "GenMsgCycleTime";

/// The range `BA_DEF_ BO_ "GenMsgCycleTime" INT min max` declares, when it
/// declares one (`min < max`; `INT 0 0` is the editors' "no range").
fn declared_cycle_range(dbc: &Dbc) -> Option<(f64, f64)> {
    dbc.attribute_definitions.iter().find_map(|d| match d {
        AttributeDefinition::Message(
            name,
            AttributeValueType::Int(lo, hi)
            | AttributeValueType::Hex(lo, hi)
            | AttributeValueType::Float(lo, hi),
        ) if name == CYCLE_ATTRIBUTE => {
            let (lo, hi) = (numeric(lo), numeric(hi));
            (lo < hi).then_some((lo, hi))
        }
        _ => None,
    })
}

/// A `GenMsgCycleTime` value as a cycle time: `Ok(None)` for 0 ("not
/// given"), else a whole number of ms inside the declared range and
/// [`CYCLE_MS_RANGE`]; the error says which rule the value breaks.
fn cycle_ms(v: &AttributeValue, declared: Option<(f64, f64)>) -> Result<Option<u32>, String> {
    let x = match *v {
        AttributeValue::Uint(u) => u as f64,
        AttributeValue::Int(i) => i as f64,
        AttributeValue::Double(d) => d,
        AttributeValue::String(ref t) => {
            return Err(format!("{CYCLE_ATTRIBUTE} {t:?} is not a number of ms"));
        }
    };
    if let Some((lo, hi)) = declared
        && !(lo..=hi).contains(&x)
    {
        return Err(format!(
            "{CYCLE_ATTRIBUTE} {x} is outside the attribute's declared range [{lo}, {hi}] (BA_DEF_)"
        ));
    }
    if x == 0.0 {
        return Ok(None);
    }
    let (lo, hi) = (*CYCLE_MS_RANGE.start(), *CYCLE_MS_RANGE.end());
    if !(x.fract() == 0.0 && (f64::from(lo)..=f64::from(hi)).contains(&x)) {
        return Err(format!(
            "{CYCLE_ATTRIBUTE} {x} ms is outside the cycle times the runtime supports, \
             {lo}..={hi} ms (0: not given)"
        ));
    }
    Ok(Some(x as u32))
}

/// The `GenMsgCycleTime` default (`BA_DEF_DEF_`), checked like a message value.
fn default_cycle_ms(dbc: &Dbc, declared: Option<(f64, f64)>) -> Result<Option<u32>, DbcError> {
    let mut defaults = dbc
        .attribute_defaults
        .iter()
        .filter(|d| d.name == CYCLE_ATTRIBUTE);
    let Some(first) = defaults.next() else {
        return Ok(None);
    };
    let attr_err = |problem: String| DbcError::Attribute {
        attribute: CYCLE_ATTRIBUTE.into(),
        problem,
    };
    if defaults.next().is_some() {
        return Err(attr_err("the default (BA_DEF_DEF_) is given twice".into()));
    }
    cycle_ms(&first.value, declared).map_err(|p| attr_err(format!("default (BA_DEF_DEF_): {p}")))
}

/// The 64-byte-payload bit set of a signal (bit `pos` of word `pos / 64`).
fn bit_set(s: &SignalLayout, dlc: usize) -> [u64; 8] {
    let mut set = [0u64; 8];
    if let Some(bits) = s.bit_positions(dlc) {
        for pos in bits {
            if let Some(w) = set.get_mut(pos / 64) {
                *w |= 1u64 << (pos % 64);
            }
        }
    }
    set
}

/// Whether two signals can be present in the same frame (plain signals and
/// the multiplexor always; multiplexed ones on the same page).
fn coexist(a: Multiplex, b: Multiplex) -> bool {
    match (a, b) {
        (Multiplex::Multiplexed(x), Multiplex::Multiplexed(y)) => x == y,
        _ => true,
    }
}

fn role_of(name: &str) -> Role {
    let lower = name.to_ascii_lowercase();
    if lower.ends_with("counter") {
        Role::Counter
    } else if lower.ends_with("checksum") || lower.ends_with("crc") {
        Role::Checksum
    } else {
        Role::Data
    }
}

impl Database {
    /// Parse DBC text and build every layout.
    pub fn parse(text: &str) -> Result<Database, DbcError> {
        if text.len() > MAX_DBC_BYTES {
            return Err(DbcError::TooLarge {
                bytes: text.len(),
                limit: MAX_DBC_BYTES,
            });
        }
        let dbc = Dbc::try_from(text).map_err(|e| DbcError::Parse(e.to_string()))?;
        Database::from_ast(&dbc)
    }

    /// Build layouts from a parsed DBC.
    pub fn from_ast(dbc: &Dbc) -> Result<Database, DbcError> {
        if let Some(x) = dbc.extended_multiplex.first() {
            let message = dbc
                .messages
                .iter()
                .find(|m| m.id == x.message_id)
                .map_or_else(|| format!("{:?}", x.message_id), |m| m.name.clone());
            return Err(DbcError::Signal {
                message,
                signal: x.signal_name.clone(),
                problem: "extended multiplexing (SG_MUL_VAL_) is not supported".into(),
            });
        }
        let declared = declared_cycle_range(dbc);
        let default_cycle = default_cycle_ms(dbc, declared)?;
        let mut messages: Vec<MessageLayout> = Vec::with_capacity(dbc.messages.len());
        for m in &dbc.messages {
            let (id, extended) = match m.id {
                MessageId::Standard(id) => (u32::from(id), false),
                MessageId::Extended(id) => (id, true),
            };
            let merr = |problem: String| DbcError::Message {
                message: m.name.clone(),
                problem,
            };
            if !extended && id > 0x7FF {
                return Err(merr(format!("standard ID {id:#x} exceeds 11 bits")));
            }
            if messages
                .iter()
                .any(|o| o.id == id && o.extended == extended)
            {
                return Err(merr(format!("ID {id:#x} is defined twice")));
            }
            if let Some(o) = messages.iter().find(|o| o.name == m.name) {
                return Err(merr(format!(
                    "the name is used twice (IDs {:#x} and {id:#x})",
                    o.id
                )));
            }
            let dlc = usize::try_from(m.size).unwrap_or(usize::MAX);
            if dlc > MAX_DLC {
                return Err(merr(format!(
                    "{} bytes: CAN FD messages are not supported (at most {MAX_DLC})",
                    m.size
                )));
            }
            let mut values = dbc
                .attribute_values_message
                .iter()
                .filter(|a| a.name == CYCLE_ATTRIBUTE && a.message_id == m.id);
            let cycle_time_ms = match values.next() {
                None => default_cycle,
                Some(a) => {
                    if values.next().is_some() {
                        return Err(merr(format!("{CYCLE_ATTRIBUTE} is given twice")));
                    }
                    cycle_ms(&a.value, declared)
                        .map_err(merr)?
                        .or(default_cycle)
                }
            };
            let mut signals: Vec<SignalLayout> = Vec::with_capacity(m.signals.len());
            for s in &m.signals {
                let layout = signal_layout(dbc, m, s, dlc)?;
                if signals.iter().any(|o| o.name == layout.name) {
                    return Err(sig_err(m, &layout, "defined twice in the message"));
                }
                signals.push(layout);
            }
            let sets: Vec<[u64; 8]> = signals.iter().map(|s| bit_set(s, dlc)).collect();
            for (i, (a, sa)) in signals.iter().zip(&sets).enumerate() {
                for (b, sb) in signals.iter().zip(&sets).take(i) {
                    let shared = sa.iter().zip(sb).position(|(x, y)| x & y != 0);
                    if let Some(w) = shared
                        && coexist(a.multiplex, b.multiplex)
                    {
                        let bit = w * 64 + (sa[w] & sb[w]).trailing_zeros() as usize;
                        return Err(sig_err(
                            m,
                            a,
                            &format!(
                                "its bits overlap signal {} (payload bit {bit}, byte {} bit {})",
                                b.name,
                                bit / 8,
                                bit % 8
                            ),
                        ));
                    }
                }
            }
            let find = |role: Role, what: &str| -> Result<Option<usize>, DbcError> {
                let mut it = signals.iter().enumerate().filter(|(_, s)| s.role == role);
                let first = it.next().map(|(i, _)| i);
                if let Some((_, second)) = it.next() {
                    return Err(merr(format!(
                        "two {what} signals (the second is {})",
                        second.name
                    )));
                }
                Ok(first)
            };
            let counter = find(Role::Counter, "counter")?;
            let checksum = find(Role::Checksum, "checksum")?;
            let mut muxes = signals
                .iter()
                .enumerate()
                .filter(|(_, s)| s.multiplex == Multiplex::Multiplexor);
            let multiplexor = muxes.next().map(|(i, _)| i);
            if let Some((_, second)) = muxes.next() {
                return Err(sig_err(
                    m,
                    second,
                    "a second multiplexor (only simple multiplexing is supported)",
                ));
            }
            if multiplexor.is_none()
                && let Some(s) = signals
                    .iter()
                    .find(|s| matches!(s.multiplex, Multiplex::Multiplexed(_)))
            {
                return Err(sig_err(
                    m,
                    s,
                    "multiplexed, but the message has no multiplexor signal",
                ));
            }
            if let Some(i) = counter {
                let s = &signals[i];
                if s.kind != ValueKind::Unsigned || s.size > 8 {
                    return Err(sig_err(
                        m,
                        s,
                        "a counter must be unsigned and at most 8 bits",
                    ));
                }
            }
            if let Some(i) = checksum {
                let s = &signals[i];
                let aligned = match s.byte_order {
                    ByteOrder::Intel => s.start_bit.is_multiple_of(8),
                    ByteOrder::Motorola => s.start_bit % 8 == 7,
                };
                if s.kind != ValueKind::Unsigned || s.size != 8 || !aligned {
                    return Err(sig_err(
                        m,
                        s,
                        "a checksum must be an unsigned, byte-aligned 8-bit signal (CRC-8)",
                    ));
                }
            }
            messages.push(MessageLayout {
                id,
                extended,
                name: m.name.clone(),
                dlc: dlc as u8,
                cycle_time_ms,
                signals,
                multiplexor,
                counter,
                checksum,
            });
        }
        Ok(Database { messages })
    }

    /// Every message, in DBC order.
    pub fn messages(&self) -> &[MessageLayout] {
        &self.messages
    }

    /// The message with this ID (standard or extended), and its index.
    pub fn by_id(&self, id: u32, extended: bool) -> Option<(usize, &MessageLayout)> {
        self.messages
            .iter()
            .enumerate()
            .find(|(_, m)| m.id == id && m.extended == extended)
    }

    /// The message named `name`, and its index.
    pub fn by_name(&self, name: &str) -> Option<(usize, &MessageLayout)> {
        self.messages
            .iter()
            .enumerate()
            .find(|(_, m)| m.name == name)
    }
}

fn sig_err(m: &can_dbc::Message, s: &SignalLayout, problem: &str) -> DbcError {
    DbcError::Signal {
        message: m.name.clone(),
        signal: s.name.clone(),
        problem: problem.into(),
    }
}

fn signal_layout(
    dbc: &Dbc,
    m: &can_dbc::Message,
    s: &can_dbc::Signal,
    dlc: usize,
) -> Result<SignalLayout, DbcError> {
    let serr = |problem: String| DbcError::Signal {
        message: m.name.clone(),
        signal: s.name.clone(),
        problem,
    };
    if !(1..=64).contains(&s.size) {
        return Err(serr(format!("{} bits; 1 to 64 are supported", s.size)));
    }
    if s.start_bit >= 512 {
        return Err(serr(format!(
            "start bit {} is outside any CAN payload",
            s.start_bit
        )));
    }
    let float = dbc
        .signal_extended_value_type_list
        .iter()
        .find(|v| v.message_id == m.id && v.signal_name == s.name)
        .map(|v| v.signal_extended_value_type);
    let kind = match (float, s.value_type) {
        (Some(SignalExtendedValueType::IEEEfloat32Bit), _) => {
            if s.size != 32 {
                return Err(serr(format!(
                    "a float signal must be 32 bits, not {}",
                    s.size
                )));
            }
            ValueKind::Float32
        }
        (Some(SignalExtendedValueType::IEEEdouble64bit), _) => {
            if s.size != 64 {
                return Err(serr(format!(
                    "a double signal must be 64 bits, not {}",
                    s.size
                )));
            }
            ValueKind::Float64
        }
        (_, ValueType::Signed) => ValueKind::Signed,
        (_, ValueType::Unsigned) => ValueKind::Unsigned,
    };
    let multiplex = match s.multiplexer_indicator {
        MultiplexIndicator::Plain => Multiplex::Plain,
        MultiplexIndicator::Multiplexor => Multiplex::Multiplexor,
        MultiplexIndicator::MultiplexedSignal(v) => Multiplex::Multiplexed(v),
        MultiplexIndicator::MultiplexorAndMultiplexedSignal(_) => {
            return Err(serr(
                "extended multiplexing (a multiplexed multiplexor) is not supported".into(),
            ));
        }
    };
    if !(s.factor.is_finite() && s.factor != 0.0 && s.offset.is_finite()) {
        return Err(serr(format!(
            "factor {} / offset {} unusable",
            s.factor, s.offset
        )));
    }
    let values = dbc
        .value_descriptions
        .iter()
        .find_map(|v| match v {
            ValueDescription::Signal {
                message_id,
                name,
                value_descriptions,
            } if *message_id == m.id && *name == s.name => Some(
                value_descriptions
                    .iter()
                    .map(|d| (d.id, d.description.clone()))
                    .collect(),
            ),
            _ => None,
        })
        .unwrap_or_default();
    let layout = SignalLayout {
        name: s.name.clone(),
        start_bit: s.start_bit as u16,
        size: s.size as u8,
        byte_order: match s.byte_order {
            DbcOrder::LittleEndian => ByteOrder::Intel,
            DbcOrder::BigEndian => ByteOrder::Motorola,
        },
        kind,
        factor: s.factor,
        offset: s.offset,
        min: numeric(&s.min),
        max: numeric(&s.max),
        unit: s.unit.clone(),
        multiplex,
        role: role_of(&s.name),
        values,
    };
    if layout.bit_positions(dlc).is_none() {
        return Err(serr(format!(
            "bits {}|{}@{} fall outside the {dlc}-byte message",
            s.start_bit,
            s.size,
            if layout.byte_order == ByteOrder::Intel {
                1
            } else {
                0
            }
        )));
    }
    Ok(layout)
}
