//! A DBC parsed once, at start, into fixed message layouts.
//!
//! Owns the translation from the `can-dbc` crate's AST to [`MessageLayout`]s:
//! IDs, lengths (classic CAN up to 8 bytes, CAN FD up to 64, the DBC's
//! `VFrameFormat` and `CANFD_BRS`), cycle times (`GenMsgCycleTime`, message
//! value or default), signals with their byte order, sign, float type
//! (`SIG_VALTYPE_`), range, value table and multiplexing (simple, and
//! extended with `SG_MUL_VAL_`: each multiplexed signal's switch and value
//! ranges, cascaded and independent switches), and the counter and checksum
//! signals, found by name.
//!
//! A real vehicle's DBC holds hundreds of messages, some of which the codec
//! cannot honour; the runtime uses a handful. So a message the codec cannot
//! honour is **left out, not the file**: it is listed in
//! [`Database::skipped`] with a [`SkipReason`] and words naming the message
//! and signal, which the binaries print as warnings, and a mapping that binds
//! it is refused naming it ([`crate::mapping`]). The reasons: Vector's
//! `VECTOR__INDEPENDENT_SIG_MSG` pseudo-message, a standard ID above 11 bits,
//! an ID or name defined twice (the second is left out), a length no frame
//! has, an unusable cycle time, ambiguous or cyclic multiplexing (several
//! multiplexors and no `SG_MUL_VAL_` to say which one a signal is under, a
//! switch that is no multiplexor), signals outside their
//! message, floats of the wrong width, two signals with one name, signals
//! whose bits overlap (outside multiplexing: signals of different pages may
//! share bits), a multiplexed signal without a multiplexor, two counters or
//! two checksums, a counter that is not unsigned ≤ 8 bits, a checksum that is
//! not unsigned ≤ 16 bits (which checksum shape each end-to-end scheme needs
//! is checked where the scheme is chosen, [`crate::e2e`]).
//!
//! A message that loads but gives itself a frame-format attribute the codec
//! does not honour as written (an extended `VFrameFormat` on an 11-bit ID or
//! a standard one on a 29-bit ID, `CANFD_BRS` on a classic frame or neither
//! 0 nor 1) is kept, as its ID and length say, and listed in
//! [`Database::notes`], which the binaries print as warnings.
//!
//! The whole file is refused only when it does not parse, is longer than
//! [`MAX_DBC_BYTES`], or its `GenMsgCycleTime` default or declared range is
//! unusable. The `GenMsgCycleTime` values honour the attribute's declared
//! range (`BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535`, when `min < max`)
//! and, whatever it declares, the runtime's [`CYCLE_MS_RANGE`] (0 is "not
//! given"). A file's bytes are UTF-8 or, failing that, Windows-1252 (as
//! CANdb++ writes them; Latin-1 is its subset). This module does no I/O: the
//! caller reads the file, with the same limit (never a device or a FIFO read
//! whole). Loading allocates; lookups do not.

use core::ops::RangeInclusive;

use can_dbc::{
    AttributeDefinition, AttributeValue, AttributeValueType, ByteOrder as DbcOrder, Dbc, MessageId,
    MultiplexIndicator, NumericValue, SignalExtendedValueType, ValueDescription, ValueType,
};

use crate::frame::is_fd_len;
use crate::layout::{
    ByteOrder, MAX_DLC, MAX_PAYLOAD, MessageLayout, Multiplex, MuxCondition, Role, SignalLayout,
    ValueKind,
};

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
}

/// Every message of a DBC, as fixed layouts.
#[derive(Debug, Clone, PartialEq)]
pub struct Database {
    messages: Vec<MessageLayout>,
    skipped: Vec<Skipped>,
    notes: Vec<Note>,
}

/// A message that loaded, but with an attribute the codec does not honour
/// as written: a warning at start, never an error (the frame is sent and
/// read as its ID and length say).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Note {
    /// Message name.
    pub message: String,
    /// What was ignored, and what the codec does instead.
    pub problem: String,
}

impl core::fmt::Display for Note {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "message {}: {}", self.message, self.problem)
    }
}

/// The frame-format attributes a message gives itself (`BA_ ... BO_ id`,
/// not the file's defaults, which real DBCs set for every message) that
/// contradict what loaded: an extended format on an 11-bit ID or a standard
/// one on a 29-bit ID (the ID decides), bit rate switching on a classic
/// frame, a `CANFD_BRS` that is neither 0 nor 1.
fn frame_notes(dbc: &Dbc, m: &can_dbc::Message, layout: &MessageLayout) -> Vec<Note> {
    let own = |attribute: &str| {
        dbc.attribute_values_message
            .iter()
            .any(|a| a.name == attribute && a.message_id == m.id)
            .then(|| message_attribute(dbc, attribute, m.id))
            .flatten()
    };
    let mut problems = Vec::new();
    if let Some(format) = own("VFrameFormat") {
        let format = format.trim();
        let (bits, as_) = if layout.extended {
            ("29-bit", "an extended")
        } else {
            ("11-bit", "a standard")
        };
        if (format.starts_with("Extended") && !layout.extended)
            || (format.starts_with("Standard") && layout.extended)
        {
            problems.push(format!(
                "VFrameFormat {format} on the {bits} ID {:#x}: sent and read as {as_} frame (the ID decides)",
                layout.id
            ));
        }
    }
    if let Some(brs) = own("CANFD_BRS") {
        let brs = brs.trim();
        if !layout.fd {
            problems.push(format!(
                "CANFD_BRS {brs} on a classic CAN frame: ignored (bit rate switching is CAN FD's)"
            ));
        } else if brs != "0" && brs != "1" {
            problems.push(format!(
                "CANFD_BRS {brs} is neither 0 nor 1: sent without bit rate switching"
            ));
        }
    }
    problems
        .into_iter()
        .map(|problem| Note {
            message: m.name.clone(),
            problem,
        })
        .collect()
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

/// The conditions up signal `i`'s chain of switches: (switch, ranges).
fn chain(signals: &[SignalLayout], i: usize) -> Vec<(usize, &[(u64, u64)])> {
    let mut out = Vec::new();
    let mut at = i;
    while let Some(c) = signals.get(at).and_then(|s| s.mux.as_ref()) {
        if out.len() > signals.len() {
            break;
        }
        out.push((c.switch, c.ranges.as_slice()));
        at = c.switch;
    }
    out
}

/// Whether two signals can be present in the same frame: unless, for some
/// switch both depend on, no value satisfies both conditions.
fn coexist(signals: &[SignalLayout], a: usize, b: usize) -> bool {
    let (ca, cb) = (chain(signals, a), chain(signals, b));
    let meet = |x: &[(u64, u64)], y: &[(u64, u64)]| {
        x.iter()
            .any(|&(lo, hi)| y.iter().any(|&(lo2, hi2)| lo <= hi2 && lo2 <= hi))
    };
    ca.iter().all(|(sw, ra)| {
        cb.iter()
            .filter(|(s2, _)| s2 == sw)
            .all(|(_, rb)| meet(ra, rb))
    })
}

/// Give every multiplexed signal its condition: from its `SG_MUL_VAL_` entry
/// (switch by name, value ranges), else the message's one multiplexor and
/// its `m<value>`; refuse what is ambiguous, unknown or cyclic.
fn resolve_multiplexing(
    dbc: &Dbc,
    m: &can_dbc::Message,
    signals: &mut [SignalLayout],
) -> Result<(), MessageProblem> {
    let entries: Vec<_> = dbc
        .extended_multiplex
        .iter()
        .filter(|x| x.message_id == m.id)
        .collect();
    let mux_err = |signal: &str, problem: String| {
        (SkipReason::Multiplexing, Some(signal.to_string()), problem)
    };
    for x in &entries {
        if !signals.iter().any(|s| s.name == x.signal_name) {
            return Err(mux_err(
                &x.signal_name,
                "named by SG_MUL_VAL_ but not a signal of the message".into(),
            ));
        }
        if entries
            .iter()
            .filter(|y| y.signal_name == x.signal_name)
            .count()
            > 1
        {
            return Err(mux_err(&x.signal_name, "given twice in SG_MUL_VAL_".into()));
        }
    }
    let roots: Vec<usize> = signals
        .iter()
        .enumerate()
        .filter(|(_, s)| s.multiplex == Multiplex::Multiplexor)
        .map(|(i, _)| i)
        .collect();
    for i in 0..signals.len() {
        let name = signals[i].name.clone();
        let entry = entries.iter().find(|x| x.signal_name == name);
        let value = match signals[i].multiplex {
            Multiplex::Multiplexed(v) | Multiplex::MultiplexedMultiplexor(v) => v,
            _ => {
                if entry.is_some() {
                    return Err(mux_err(
                        &name,
                        "given a switch by SG_MUL_VAL_ but not multiplexed (m) in its SG_ line"
                            .into(),
                    ));
                }
                continue;
            }
        };
        let cond = match entry {
            Some(x) => {
                let switch = signals
                    .iter()
                    .position(|s| s.name == x.multiplexor_signal_name)
                    .ok_or_else(|| {
                        mux_err(
                            &name,
                            format!(
                                "its switch {} is not a signal of the message",
                                x.multiplexor_signal_name
                            ),
                        )
                    })?;
                if switch == i || !signals[switch].multiplex.is_switch() {
                    return Err(mux_err(
                        &name,
                        format!(
                            "its switch {} is not a multiplexor (M or mNM)",
                            x.multiplexor_signal_name
                        ),
                    ));
                }
                let ranges: Vec<(u64, u64)> = x
                    .mappings
                    .iter()
                    .map(|r| (r.min_value, r.max_value))
                    .collect();
                if ranges.is_empty() || ranges.iter().any(|(lo, hi)| lo > hi) {
                    return Err(mux_err(
                        &name,
                        format!("SG_MUL_VAL_ ranges {ranges:?}: none, or one upside down"),
                    ));
                }
                MuxCondition { switch, ranges }
            }
            None => match roots.as_slice() {
                [r] if *r != i => MuxCondition {
                    switch: *r,
                    ranges: vec![(value, value)],
                },
                [] | [_] => {
                    return Err(mux_err(
                        &name,
                        "multiplexed, but the message has no multiplexor signal".into(),
                    ));
                }
                many => {
                    let names: Vec<&str> = many.iter().map(|&r| signals[r].name.as_str()).collect();
                    return Err(mux_err(
                        &name,
                        format!(
                            "the message has several multiplexors ({}) and no SG_MUL_VAL_ says which one this signal is under",
                            names.join(", ")
                        ),
                    ));
                }
            },
        };
        signals[i].mux = Some(cond);
    }
    for (i, s) in signals.iter().enumerate() {
        if chain(signals, i).len() > signals.len() {
            return Err(mux_err(&s.name, "its multiplexors form a cycle".into()));
        }
    }
    Ok(())
}

fn role_of(name: &str) -> Role {
    let lower = name.to_ascii_lowercase();
    if lower.ends_with("counter") {
        Role::Counter
    } else if lower.ends_with("checksum") || lower.ends_with("chksum") || lower.ends_with("crc") {
        Role::Checksum
    } else {
        Role::Data
    }
}

/// Why one message of a DBC is left out (the rest of the file loads).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SkipReason {
    /// Vector's `VECTOR__INDEPENDENT_SIG_MSG`, the editor's holder of
    /// signals that belong to no message: not a frame.
    PseudoMessage,
    /// A standard ID above 11 bits.
    IdRange,
    /// Another message of the file has this ID.
    DuplicateId,
    /// Another message of the file has this name.
    DuplicateName,
    /// A length no CAN or CAN FD frame has.
    Length,
    /// Its `GenMsgCycleTime` is unusable.
    CycleTime,
    /// A signal the codec cannot represent (width, float width, factor).
    Signal,
    /// A signal whose bits fall outside the message.
    SignalOutside,
    /// Two signals with one name.
    DuplicateSignal,
    /// Two signals present together share bits.
    Overlap,
    /// Multiplexing that cannot be read: a multiplexed signal without a
    /// multiplexor, several multiplexors and no `SG_MUL_VAL_` to choose, an
    /// `SG_MUL_VAL_` naming no signal or a switch that is none, a cycle.
    Multiplexing,
    /// Two counter signals, or a counter that is not unsigned ≤ 8 bits.
    Counter,
    /// Two checksum signals, or a checksum that is not unsigned ≤ 16 bits.
    Checksum,
}

impl SkipReason {
    /// A short name for reports and tests.
    pub const fn name(self) -> &'static str {
        match self {
            SkipReason::PseudoMessage => "pseudo_message",
            SkipReason::IdRange => "id_range",
            SkipReason::DuplicateId => "duplicate_id",
            SkipReason::DuplicateName => "duplicate_name",
            SkipReason::Length => "length",
            SkipReason::CycleTime => "cycle_time",
            SkipReason::Signal => "signal",
            SkipReason::SignalOutside => "signal_outside",
            SkipReason::DuplicateSignal => "duplicate_signal",
            SkipReason::Overlap => "overlap",
            SkipReason::Multiplexing => "multiplexing",
            SkipReason::Counter => "counter",
            SkipReason::Checksum => "checksum",
        }
    }
}

/// A message of the DBC that did not load, and why: a warning at start,
/// an error only if the mapping binds it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Skipped {
    /// Message name.
    pub message: String,
    /// Its CAN ID.
    pub id: u32,
    /// Whether the ID is extended.
    pub extended: bool,
    /// The signal at fault, when one is.
    pub signal: Option<String>,
    /// The kind of problem.
    pub reason: SkipReason,
    /// What is wrong, in words.
    pub problem: String,
}

impl core::fmt::Display for Skipped {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match &self.signal {
            Some(s) => write!(f, "message {}, signal {s}: {}", self.message, self.problem),
            None => write!(f, "message {}: {}", self.message, self.problem),
        }
    }
}

/// The name Vector's editors give the holder of unassigned signals.
pub const PSEUDO_MESSAGE: &str = "VECTOR__INDEPENDENT_SIG_MSG";

/// The value of an attribute for a message, resolved through its `ENUM`
/// list (an enum value is stored as its index) and its default.
fn message_attribute(dbc: &Dbc, attribute: &str, id: MessageId) -> Option<String> {
    let enum_values = dbc.attribute_definitions.iter().find_map(|d| match d {
        AttributeDefinition::Message(name, AttributeValueType::Enum(values))
            if name == attribute =>
        {
            Some(values)
        }
        _ => None,
    });
    let text = |v: &AttributeValue| -> Option<String> {
        match (v, enum_values) {
            (AttributeValue::String(t), _) => Some(t.clone()),
            (AttributeValue::Uint(i), Some(values)) => values.get(*i as usize).cloned(),
            (AttributeValue::Int(i), Some(values)) => {
                values.get(usize::try_from(*i).ok()?).cloned()
            }
            (AttributeValue::Uint(i), None) => Some(i.to_string()),
            (AttributeValue::Int(i), None) => Some(i.to_string()),
            (AttributeValue::Double(d), _) => Some(d.to_string()),
        }
    };
    dbc.attribute_values_message
        .iter()
        .find(|a| a.name == attribute && a.message_id == id)
        .and_then(|a| text(&a.value))
        .or_else(|| {
            dbc.attribute_defaults
                .iter()
                .find(|d| d.name == attribute)
                .and_then(|d| text(&d.value))
        })
}

/// Decode DBC bytes to text: UTF-8 when they are, else Windows-1252 (which
/// CANdb++ writes; every byte decodes, Latin-1's included).
pub fn decode_text(bytes: &[u8]) -> std::borrow::Cow<'_, str> {
    match core::str::from_utf8(bytes) {
        Ok(t) => std::borrow::Cow::Borrowed(t.strip_prefix('\u{feff}').unwrap_or(t)),
        Err(_) => {
            encoding_rs::WINDOWS_1252
                .decode_without_bom_handling(bytes)
                .0
        }
    }
}

impl Database {
    /// Parse DBC text and build every layout; messages the codec cannot
    /// honour are left out and listed in [`Database::skipped`].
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

    /// Parse a DBC file's bytes: UTF-8, or Windows-1252 / Latin-1 as
    /// Vector's CANdb++ writes them ([`decode_text`]).
    pub fn parse_bytes(bytes: &[u8]) -> Result<Database, DbcError> {
        if bytes.len() > MAX_DBC_BYTES {
            return Err(DbcError::TooLarge {
                bytes: bytes.len(),
                limit: MAX_DBC_BYTES,
            });
        }
        Database::parse(&decode_text(bytes))
    }

    /// Build layouts from a parsed DBC.
    pub fn from_ast(dbc: &Dbc) -> Result<Database, DbcError> {
        let declared = declared_cycle_range(dbc);
        let default_cycle = default_cycle_ms(dbc, declared)?;
        let mut messages: Vec<MessageLayout> = Vec::with_capacity(dbc.messages.len());
        let mut skipped: Vec<Skipped> = Vec::new();
        let mut notes: Vec<Note> = Vec::new();
        for m in &dbc.messages {
            let (id, extended) = match m.id {
                MessageId::Standard(id) => (u32::from(id), false),
                MessageId::Extended(id) => (id, true),
            };
            let skip = |reason: SkipReason, signal: Option<&str>, problem: String| Skipped {
                message: m.name.clone(),
                id,
                extended,
                signal: signal.map(str::to_owned),
                reason,
                problem,
            };
            if m.name == PSEUDO_MESSAGE {
                skipped.push(skip(
                    SkipReason::PseudoMessage,
                    None,
                    "Vector's holder of signals that belong to no message, not a frame".into(),
                ));
                continue;
            }
            if let Some(o) = messages
                .iter()
                .find(|o| o.id == id && o.extended == extended)
            {
                skipped.push(skip(
                    SkipReason::DuplicateId,
                    None,
                    format!("ID {id:#x} is defined twice (first by {})", o.name),
                ));
                continue;
            }
            if let Some(o) = messages.iter().find(|o| o.name == m.name) {
                skipped.push(skip(
                    SkipReason::DuplicateName,
                    None,
                    format!("the name is used twice (IDs {:#x} and {id:#x})", o.id),
                ));
                continue;
            }
            match message_layout(dbc, m, id, extended, declared, default_cycle) {
                Ok(layout) => {
                    notes.extend(frame_notes(dbc, m, &layout));
                    messages.push(layout);
                }
                Err((reason, signal, problem)) => {
                    skipped.push(skip(reason, signal.as_deref(), problem));
                }
            }
        }
        Ok(Database {
            messages,
            skipped,
            notes,
        })
    }

    /// Every message, in DBC order.
    pub fn messages(&self) -> &[MessageLayout] {
        &self.messages
    }

    /// The messages left out, in DBC order, each with its reason.
    pub fn skipped(&self) -> &[Skipped] {
        &self.skipped
    }

    /// The messages that loaded with an attribute ignored, in DBC order.
    pub fn notes(&self) -> &[Note] {
        &self.notes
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

    /// Why the message named `name` was left out, if it was.
    pub fn skipped_named(&self, name: &str) -> Option<&Skipped> {
        self.skipped.iter().find(|s| s.message == name)
    }
}

/// A message's problem: its kind, the signal at fault, the words.
type MessageProblem = (SkipReason, Option<String>, String);

fn message_layout(
    dbc: &Dbc,
    m: &can_dbc::Message,
    id: u32,
    extended: bool,
    declared: Option<(f64, f64)>,
    default_cycle: Option<u32>,
) -> Result<MessageLayout, MessageProblem> {
    let merr = |reason: SkipReason, problem: String| (reason, None, problem);
    if !extended && id > 0x7FF {
        return Err(merr(
            SkipReason::IdRange,
            format!("standard ID {id:#x} exceeds 11 bits"),
        ));
    }
    let dlc = usize::try_from(m.size).unwrap_or(usize::MAX);
    if dlc > MAX_PAYLOAD || !is_fd_len(dlc) {
        return Err(merr(
            SkipReason::Length,
            format!(
                "{} bytes is not a CAN length (0 to 8) or a CAN FD one (12, 16, 20, 24, 32, 48, 64)",
                m.size
            ),
        ));
    }
    let format = message_attribute(dbc, "VFrameFormat", m.id);
    let fd = dlc > MAX_DLC || format.as_deref().is_some_and(|f| f.ends_with("CAN_FD"));
    let brs = fd && message_attribute(dbc, "CANFD_BRS", m.id).is_none_or(|v| v.trim() == "1");
    let mut values = dbc
        .attribute_values_message
        .iter()
        .filter(|a| a.name == CYCLE_ATTRIBUTE && a.message_id == m.id);
    let cycle_time_ms = match values.next() {
        None => default_cycle,
        Some(a) => {
            if values.next().is_some() {
                return Err(merr(
                    SkipReason::CycleTime,
                    format!("{CYCLE_ATTRIBUTE} is given twice"),
                ));
            }
            cycle_ms(&a.value, declared)
                .map_err(|p| merr(SkipReason::CycleTime, p))?
                .or(default_cycle)
        }
    };
    let mut signals: Vec<SignalLayout> = Vec::with_capacity(m.signals.len());
    for s in &m.signals {
        let layout = signal_layout(dbc, m, s, dlc)?;
        if signals.iter().any(|o| o.name == layout.name) {
            return Err(sig_err(
                SkipReason::DuplicateSignal,
                &layout,
                "defined twice in the message",
            ));
        }
        signals.push(layout);
    }
    resolve_multiplexing(dbc, m, &mut signals)?;
    let sets: Vec<[u64; 8]> = signals.iter().map(|s| bit_set(s, dlc)).collect();
    for (i, (a, sa)) in signals.iter().zip(&sets).enumerate() {
        for (j, (b, sb)) in signals.iter().zip(&sets).enumerate().take(i) {
            let shared = sa.iter().zip(sb).position(|(x, y)| x & y != 0);
            if let Some(w) = shared
                && coexist(&signals, i, j)
            {
                let bit = w * 64 + (sa[w] & sb[w]).trailing_zeros() as usize;
                return Err(sig_err(
                    SkipReason::Overlap,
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
    let find =
        |role: Role, reason: SkipReason, what: &str| -> Result<Option<usize>, MessageProblem> {
            let mut it = signals.iter().enumerate().filter(|(_, s)| s.role == role);
            let first = it.next().map(|(i, _)| i);
            if let Some((_, second)) = it.next() {
                return Err(merr(
                    reason,
                    format!("two {what} signals (the second is {})", second.name),
                ));
            }
            Ok(first)
        };
    let counter = find(Role::Counter, SkipReason::Counter, "counter")?;
    let checksum = find(Role::Checksum, SkipReason::Checksum, "checksum")?;
    let multiplexor = signals
        .iter()
        .position(|s| s.multiplex == Multiplex::Multiplexor);
    if let Some(i) = counter {
        let s = &signals[i];
        if s.kind != ValueKind::Unsigned || s.size > 8 {
            return Err(sig_err(
                SkipReason::Counter,
                s,
                "a counter must be unsigned and at most 8 bits",
            ));
        }
    }
    if let Some(i) = checksum {
        let s = &signals[i];
        if s.kind != ValueKind::Unsigned || s.size > 16 {
            return Err(sig_err(
                SkipReason::Checksum,
                s,
                "a checksum must be unsigned and at most 16 bits",
            ));
        }
    }
    Ok(MessageLayout {
        id,
        extended,
        name: m.name.clone(),
        dlc: dlc as u8,
        fd,
        brs,
        cycle_time_ms,
        signals,
        multiplexor,
        counter,
        checksum,
    })
}

fn sig_err(reason: SkipReason, s: &SignalLayout, problem: &str) -> MessageProblem {
    (reason, Some(s.name.clone()), problem.into())
}

fn signal_layout(
    dbc: &Dbc,
    m: &can_dbc::Message,
    s: &can_dbc::Signal,
    dlc: usize,
) -> Result<SignalLayout, MessageProblem> {
    let serr = |problem: String| (SkipReason::Signal, Some(s.name.clone()), problem);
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
        MultiplexIndicator::MultiplexorAndMultiplexedSignal(v) => {
            Multiplex::MultiplexedMultiplexor(v)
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
        mux: None,
        role: role_of(&s.name),
        values,
    };
    if layout.bit_positions(dlc).is_none() {
        return Err((
            SkipReason::SignalOutside,
            Some(s.name.clone()),
            format!(
                "bits {}|{}@{} fall outside the {dlc}-byte message",
                s.start_bit,
                s.size,
                if layout.byte_order == ByteOrder::Intel {
                    1
                } else {
                    0
                }
            ),
        ));
    }
    Ok(layout)
}
