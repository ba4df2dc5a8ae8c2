//! A DBC parsed once, at start, into fixed message layouts.
//!
//! Owns the translation from the `can-dbc` crate's AST to [`MessageLayout`]s:
//! IDs, DLCs, cycle times (`GenMsgCycleTime`, message value or default),
//! signals with their byte order, sign, float type (`SIG_VALTYPE_`), range,
//! value table and multiplexing, and the counter and checksum signals, found
//! by name. Everything the codec cannot honour is refused here, with an
//! error naming the message and signal: CAN FD lengths, extended
//! multiplexing, signals outside their message, floats of the wrong width,
//! checksums that are not a whole byte. Loading allocates; lookups do not.

use can_dbc::{
    AttributeValue, ByteOrder as DbcOrder, Dbc, MessageId, MultiplexIndicator, NumericValue,
    SignalExtendedValueType, ValueDescription, ValueType,
};

use crate::layout::{ByteOrder, MAX_DLC, MessageLayout, Multiplex, Role, SignalLayout, ValueKind};

/// Why a DBC cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DbcError {
    /// The text is not a DBC (the parser's message gives line and column).
    #[error("DBC does not parse: {0}")]
    Parse(String),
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

fn attr_u32(v: &AttributeValue) -> Option<u32> {
    match *v {
        AttributeValue::Uint(u) => u32::try_from(u).ok(),
        AttributeValue::Int(i) => u32::try_from(i).ok(),
        AttributeValue::Double(d) if d >= 0.0 && d <= f64::from(u32::MAX) => Some(d as u32),
        _ => None,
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
        let default_cycle = dbc
            .attribute_defaults
            .iter()
            .find(|d| d.name == "GenMsgCycleTime")
            .and_then(|d| attr_u32(&d.value))
            .filter(|&ms| ms > 0);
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
            let dlc = usize::try_from(m.size).unwrap_or(usize::MAX);
            if dlc > MAX_DLC {
                return Err(merr(format!(
                    "{} bytes: CAN FD messages are not supported (at most {MAX_DLC})",
                    m.size
                )));
            }
            let cycle_time_ms = dbc
                .attribute_values_message
                .iter()
                .find(|a| a.name == "GenMsgCycleTime" && a.message_id == m.id)
                .and_then(|a| attr_u32(&a.value))
                .filter(|&ms| ms > 0)
                .or(default_cycle);
            let mut signals = Vec::with_capacity(m.signals.len());
            for s in &m.signals {
                signals.push(signal_layout(dbc, m, s, dlc)?);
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
            let multiplexor = signals
                .iter()
                .position(|s| s.multiplex == Multiplex::Multiplexor);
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
                    ByteOrder::Intel => s.start_bit % 8 == 0,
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
