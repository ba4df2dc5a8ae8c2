//! The vehicle mapping: the runtime's logical signals bound to message and
//! signal names of any DBC, with unit conversion, read from TOML at start.
//!
//! Owns [`VehicleMapping`]: a vehicle with its own DBC needs a mapping file,
//! not a recompile. Each binding converts linearly, `runtime = dbc × scale +
//! offset` on receive and the inverse on transmit (km/h → m/s is `scale =
//! 1/3.6`); the navigation command maps the DBC's raw values to the four
//! commands by name. Loading allocates; reading and writing values does not;
//! nothing here does I/O (the caller reads the file, at most
//! [`MAX_MAPPING_BYTES`]).
//!
//! The optional `[e2e]` table chooses each message's end-to-end protection
//! ([`E2eFile`]: a default scheme, AUTOSAR E2E P1 when not given, and
//! per-message schemes, checksum and counter signals, counter steps, lost
//! frames tolerated, VW magic values). The optional `rx.engage` (`mode`
//! "button" or "level") and `rx.disengage` bindings are the vehicle's engage
//! inputs ([`EngageInputs`]): their edges ask the guard to engage or to hand
//! control back.
//!
//! Resolution checks every name against the DBC (a message the DBC holds but
//! the codec left out is named with its reason), and then the meaning of
//! the bindings, each error naming the logical signal:
//! - **direction**: the runtime transmits exactly two messages, the drive
//!   command's (`tx.steer`, `tx.throttle`, `tx.brake`, `tx.engaged`,
//!   `tx.stop_*`) and the status's (`tx.guard_state`, `tx.faults`,
//!   `tx.tick_latency`, `tx.deadline_misses`); each group shares one message,
//!   the two are different messages, and no `rx.*` binding may be in either
//!   (the vehicle sends what the runtime reads);
//! - **one binding per signal**: no two logical signals on one DBC signal,
//!   none on the message's counter or checksum under its protection (the
//!   E2E layer writes them),
//!   no `tx.*` on a multiplexor or multiplexed signal (the runtime's frames
//!   do not set a multiplexor), no engage input on a multiplexor (a change
//!   of page would read as a press);
//! - **conversion**: `scale` finite and non-zero, `offset` finite; `values`
//!   only on `rx.nav_command`, where it must name exactly the four commands
//!   with distinct values, each of which the signal holds exactly (its bits,
//!   sign and `[min, max]`: encoded without a clamp, decoded back the same,
//!   and read back through `scale` and `offset` as the receive path does);
//! - **range**: what the signal can carry (its DBC `[min, max]` when given,
//!   intersected with what its bits hold), through `scale` and `offset`,
//!   must cover the logical signal's range in the runtime's units, see
//!   [`LOGICAL_RANGES`]: steer [−1, 1]; throttle, brake, the flags and the
//!   engage inputs [0, 1]; the guard state [0, 3]; the fault field [0, 65535] (its 16
//!   bits: a clamped bit field would report faults that are not there);
//!   speed, tick latency and deadline misses have no upper bound the
//!   runtime can require, and must hold 0 (a stopped vehicle, no latency, no
//!   miss); a larger value is clamped by the codec and reported.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::database::Database;
use crate::e2e::{Protection, Scheme};
use crate::layout::{Clamp, CodecError, MessageLayout, Multiplex, SignalLayout, ValueKind};

/// The largest mapping text [`VehicleMapping::parse`] takes, bytes (1 MiB;
/// the shipped mappings are 2 KiB).
pub const MAX_MAPPING_BYTES: usize = 1024 * 1024;

/// The range each logical signal takes in the runtime's units, which its
/// binding must be able to carry: `(logical, low, high)`. `rx.nav_command`
/// is checked by its `values` instead.
pub const LOGICAL_RANGES: [(&str, f64, f64); 17] = [
    ("rx.speed", 0.0, 0.0),
    ("rx.engage", 0.0, 1.0),
    ("rx.disengage", 0.0, 1.0),
    ("rx.brake_pedal", 0.0, 1.0),
    ("rx.accel_pedal", 0.0, 1.0),
    ("rx.steer_override", 0.0, 1.0),
    ("tx.steer", -1.0, 1.0),
    ("tx.throttle", 0.0, 1.0),
    ("tx.brake", 0.0, 1.0),
    ("tx.engaged", 0.0, 1.0),
    ("tx.stop_traffic_light", 0.0, 1.0),
    ("tx.stop_pedestrian", 0.0, 1.0),
    ("tx.stop_vehicle", 0.0, 1.0),
    ("tx.guard_state", 0.0, 3.0),
    ("tx.faults", 0.0, 65535.0),
    ("tx.tick_latency", 0.0, 0.0),
    ("tx.deadline_misses", 0.0, 0.0),
];

/// How the engage input's signal asks for control.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EngageMode {
    /// A momentary button: each press (the value rising through 0.5) is an
    /// engage request.
    Button,
    /// A level, such as a cruise-control "active" signal: rising through
    /// 0.5 is an engage request, falling is a disengage request.
    Level,
}

/// The optional engage and disengage inputs (a deployed unit leaves shadow
/// mode on them, without `--engage`); the guard's engage rules decide.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EngageInputs {
    /// The engage signal and how it asks.
    pub engage: Option<(Binding, EngageMode)>,
    /// A cancel button: each press is a disengage request.
    pub disengage: Option<Binding>,
}

/// The navigation commands, in [`NavValues`] order.
pub const NAV_COMMANDS: [&str; 4] = ["follow_lane", "left", "right", "straight"];

/// What was wrong with a mapping file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MappingError {
    /// Not valid TOML, or an unknown or missing key, or a value of the
    /// wrong type (the message gives the key and the line).
    #[error("mapping does not parse: {0}")]
    Parse(String),
    /// The text is longer than the loader takes.
    #[error("mapping is {bytes} bytes, more than the limit of {limit} bytes")]
    TooLarge {
        /// Bytes given.
        bytes: usize,
        /// [`MAX_MAPPING_BYTES`].
        limit: usize,
    },
    /// A binding names a message or signal the DBC does not have, or converts badly.
    #[error("mapping `{logical}`: {problem}")]
    Binding {
        /// The logical signal (`rx.speed`).
        logical: String,
        /// What is wrong.
        problem: String,
    },
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct BindingFile {
    message: String,
    signal: String,
    #[serde(default = "one")]
    scale: f64,
    #[serde(default)]
    offset: f64,
    #[serde(default)]
    values: BTreeMap<String, i64>,
    /// `rx.engage` only: "button" or "level".
    #[serde(default)]
    mode: Option<String>,
}

fn one() -> f64 {
    1.0
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct RxFile {
    speed: BindingFile,
    brake_pedal: BindingFile,
    accel_pedal: BindingFile,
    steer_override: BindingFile,
    nav_command: BindingFile,
    #[serde(default)]
    engage: Option<BindingFile>,
    #[serde(default)]
    disengage: Option<BindingFile>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct TxFile {
    steer: BindingFile,
    throttle: BindingFile,
    brake: BindingFile,
    engaged: BindingFile,
    stop_traffic_light: BindingFile,
    stop_pedestrian: BindingFile,
    stop_vehicle: BindingFile,
    guard_state: BindingFile,
    faults: BindingFile,
    tick_latency: BindingFile,
    deadline_misses: BindingFile,
}

/// One message's end-to-end protection in a mapping's `[e2e.messages.NAME]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct MessageE2eFile {
    scheme: Option<String>,
    checksum: Option<String>,
    counter: Option<String>,
    counter_step: Option<u8>,
    max_lost: Option<u8>,
    magic: Option<Magic>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(untagged)]
enum Magic {
    One(u8),
    Table(Vec<u8>),
}

/// A mapping's `[e2e]` table (also a file of its own for `statedrive can
/// --e2e FILE`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct E2eFile {
    scheme: Option<String>,
    max_lost: Option<u8>,
    #[serde(default)]
    messages: BTreeMap<String, MessageE2eFile>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct MappingFile {
    #[serde(default)]
    dbc: Option<String>,
    #[serde(default)]
    e2e: E2eFile,
    rx: RxFile,
    tx: TxFile,
}

/// A file read for its `[e2e]` table only: a mapping, or a file holding
/// just the table (other tables are not read).
#[derive(Debug, Clone, Deserialize)]
struct E2eOnlyFile {
    e2e: E2eFile,
}

fn scheme_named(logical: &str, name: &str) -> Result<Scheme, MappingError> {
    Scheme::parse(name).ok_or_else(|| {
        binding_err(
            logical,
            format!("unknown scheme {name:?} (the schemes: {})", Scheme::names()),
        )
    })
}

/// The message named `name`, or an error that says whether the DBC lacks
/// it or left it out (and why).
fn message_named<'a>(
    db: &'a Database,
    logical: &str,
    name: &str,
) -> Result<(usize, &'a MessageLayout), MappingError> {
    db.by_name(name).ok_or_else(|| {
        binding_err(
            logical,
            match db.skipped_named(name) {
                Some(skip) => format!(
                    "message {name} is in the DBC but cannot be used ({}): {skip}",
                    skip.reason.name()
                ),
                None => format!("the DBC has no message {name:?}"),
            },
        )
    })
}

impl E2eFile {
    /// Every message's protection: the `[e2e.messages.NAME]` entries, and
    /// the default `scheme` (AUTOSAR E2E P1 when none is given) on each other
    /// message's own checksum and counter. A message in `required` (those the
    /// runtime reads or writes) whose checksum does not fit the default is an
    /// error naming it; any other such message gets no checksum check.
    pub fn resolve(
        &self,
        db: &Database,
        required: &[usize],
    ) -> Result<Vec<Protection>, MappingError> {
        let default = match &self.scheme {
            Some(name) => scheme_named("e2e.scheme", name)?,
            None => Scheme::AutosarP1,
        };
        let max_lost = self.max_lost.unwrap_or(1);
        let mut out = Vec::with_capacity(db.messages().len());
        for (i, m) in db.messages().iter().enumerate() {
            let p = match Protection::new(m, default) {
                Ok(p) => p,
                Err(why) if required.contains(&i) => {
                    return Err(binding_err(
                        "e2e.scheme",
                        format!(
                            "message {} (which the runtime uses): {why}; choose its scheme in \
                             [e2e.messages.{}]",
                            m.name, m.name
                        ),
                    ));
                }
                Err(_) => Protection {
                    counter: m.counter,
                    ..Protection::NONE
                },
            };
            out.push(Protection { max_lost, ..p });
        }
        for (name, entry) in &self.messages {
            let logical = format!("e2e.messages.{name}");
            let (i, m) = message_named(db, &logical, name)?;
            let scheme = match &entry.scheme {
                Some(s) => scheme_named(&logical, s)?,
                None => default,
            };
            let signal = |what: &str, given: &Option<String>, found: Option<usize>| match given {
                None => Ok(found),
                Some(n) if n.is_empty() => Ok(None),
                Some(n) => m.signal_index(n).map(Some).ok_or_else(|| {
                    binding_err(
                        &logical,
                        format!("message {} has no {what} signal {n:?}", m.name),
                    )
                }),
            };
            let checksum = if scheme == Scheme::None {
                signal("checksum", &entry.checksum, None)?
            } else {
                signal("checksum", &entry.checksum, m.checksum)?
            };
            let magic = match &entry.magic {
                None => None,
                Some(Magic::One(b)) => Some([*b; 16]),
                Some(Magic::Table(t)) => {
                    Some(<[u8; 16]>::try_from(t.as_slice()).map_err(|_| {
                        binding_err(
                            &logical,
                            format!(
                                "magic: {} values; one per counter value, 16, or a single one",
                                t.len()
                            ),
                        )
                    })?)
                }
            };
            let p = Protection {
                scheme,
                checksum,
                counter: signal("counter", &entry.counter, m.counter)?,
                counter_step: entry.counter_step.unwrap_or(1),
                max_lost: entry.max_lost.unwrap_or(max_lost),
                magic,
            };
            p.validate(m)
                .map_err(|why| binding_err(&logical, format!("message {}: {why}", m.name)))?;
            out[i] = p;
        }
        Ok(out)
    }
}

/// Parse the `[e2e]` table of a file (a mapping, or a file holding only the
/// table) and resolve it against `db` (no message is required to fit the
/// default).
pub fn parse_e2e(text: &str, db: &Database) -> Result<Vec<Protection>, MappingError> {
    if text.len() > MAX_MAPPING_BYTES {
        return Err(MappingError::TooLarge {
            bytes: text.len(),
            limit: MAX_MAPPING_BYTES,
        });
    }
    let f: E2eOnlyFile = deserialize(text)?;
    f.e2e.resolve(db, &[])
}

fn deserialize<T: serde::de::DeserializeOwned>(text: &str) -> Result<T, MappingError> {
    let de = toml::Deserializer::parse(text).map_err(|e| MappingError::Parse(e.to_string()))?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner().to_string();
        MappingError::Parse(if path == "." || path.is_empty() {
            inner
        } else {
            format!("{path}: {inner}")
        })
    })
}

/// One logical signal resolved to a message and signal index.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Binding {
    /// Index of the message in the [`Database`].
    pub message: usize,
    /// Index of the signal in the message.
    pub signal: usize,
    /// runtime = dbc × scale + offset.
    pub scale: f64,
    /// runtime = dbc × scale + offset.
    pub offset: f64,
}

impl Binding {
    /// The runtime value of the bound signal in `data` (`None` when multiplexed out).
    pub fn read(&self, db: &Database, data: &[u8]) -> Result<Option<f64>, CodecError> {
        let m = &db.messages()[self.message];
        Ok(m.decode_signal(self.signal, data)?
            .map(|v| v * self.scale + self.offset))
    }

    /// Write a runtime value into `data`.
    pub fn write(&self, db: &Database, data: &mut [u8], value: f64) -> Result<Clamp, CodecError> {
        self.write_dbc(db, data, (value - self.offset) / self.scale)
    }

    /// Write a value in the DBC's own units (before this binding's scale and
    /// offset), e.g. a value-table entry.
    pub fn write_dbc(
        &self,
        db: &Database,
        data: &mut [u8],
        value: f64,
    ) -> Result<Clamp, CodecError> {
        db.messages()[self.message].encode_signal(data, self.signal, value)
    }
}

/// The navigation command's raw values for follow_lane, left, right, straight.
pub type NavValues = [i64; 4];

/// Every logical signal of the runtime, resolved against one DBC.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleMapping {
    /// The DBC file the mapping was written for (relative to the mapping), if named.
    pub dbc: Option<String>,
    /// Vehicle speed, m/s.
    pub speed: Binding,
    /// Brake pedal pressed (≥ 0.5).
    pub brake_pedal: Binding,
    /// Accelerator pedal pressed (≥ 0.5).
    pub accel_pedal: Binding,
    /// Driver steering override (≥ 0.5).
    pub steer_override: Binding,
    /// Navigation command.
    pub nav_command: Binding,
    /// Raw values of the navigation signal for follow_lane, left, right, straight.
    pub nav_values: NavValues,
    /// Drive command signals: steer, throttle, brake, engaged, stop TL/ped/veh.
    pub drive: [Binding; 7],
    /// Status signals: guard state, faults, tick latency (ms), deadline misses.
    pub status: [Binding; 4],
    /// The engage and disengage inputs, when the vehicle has them.
    pub engage: EngageInputs,
    /// Every message's end-to-end protection, by message index.
    pub e2e: Vec<Protection>,
}

/// Names of the drive command's bindings, in `VehicleMapping::drive` order.
pub const DRIVE_SIGNALS: [&str; 7] = [
    "steer",
    "throttle",
    "brake",
    "engaged",
    "stop_traffic_light",
    "stop_pedestrian",
    "stop_vehicle",
];
/// Names of the status's bindings, in `VehicleMapping::status` order.
pub const STATUS_SIGNALS: [&str; 4] = ["guard_state", "faults", "tick_latency", "deadline_misses"];

fn binding_err(logical: &str, problem: String) -> MappingError {
    MappingError::Binding {
        logical: logical.into(),
        problem,
    }
}

fn resolve(db: &Database, logical: &str, b: &BindingFile) -> Result<Binding, MappingError> {
    let err = |problem: String| binding_err(logical, problem);
    let (mi, m): (usize, &MessageLayout) = message_named(db, logical, &b.message)?;
    let si = m
        .signal_index(&b.signal)
        .ok_or_else(|| err(format!("message {} has no signal {:?}", m.name, b.signal)))?;
    if !(b.scale.is_finite() && b.scale != 0.0 && b.offset.is_finite()) {
        return Err(err(format!(
            "scale {} / offset {} unusable (scale must be finite and non-zero, offset finite)",
            b.scale, b.offset
        )));
    }
    if !b.values.is_empty() && logical != "rx.nav_command" {
        return Err(err("`values` is only for rx.nav_command".into()));
    }
    if b.mode.is_some() && logical != "rx.engage" {
        return Err(err("`mode` is only for rx.engage".into()));
    }
    let s = &m.signals[si];
    if logical.starts_with("tx.") && s.multiplex != Multiplex::Plain {
        return Err(err(format!(
            "signal {} of {} is multiplexed or the multiplexor; the runtime's frames do not set a multiplexor",
            s.name, m.name
        )));
    }
    if matches!(logical, "rx.engage" | "rx.disengage") && s.multiplex.is_switch() {
        return Err(err(format!(
            "signal {} of {} is a multiplexor: its value selects which signals the frame holds, \
             and a change of page would read as a press",
            s.name, m.name
        )));
    }
    Ok(Binding {
        message: mi,
        signal: si,
        scale: b.scale,
        offset: b.offset,
    })
}

/// Lowest and highest value a signal can carry in the runtime's units: its
/// DBC `[min, max]` (when given) intersected with what its bits hold,
/// through the binding's scale and offset.
fn runtime_range(s: &SignalLayout, b: &Binding) -> (f64, f64) {
    let (raw_lo, raw_hi) = match s.kind {
        ValueKind::Float32 => (-f64::from(f32::MAX), f64::from(f32::MAX)),
        ValueKind::Float64 => (-f64::MAX, f64::MAX),
        ValueKind::Unsigned | ValueKind::Signed => s.raw_range(),
    };
    let sorted = |a: f64, b: f64| if a <= b { (a, b) } else { (b, a) };
    let (mut lo, mut hi) = sorted(raw_lo * s.factor + s.offset, raw_hi * s.factor + s.offset);
    if s.has_range() {
        lo = lo.max(s.min);
        hi = hi.min(s.max);
    }
    sorted(lo * b.scale + b.offset, hi * b.scale + b.offset)
}

/// A bound for an error message: up to 6 decimals, no float noise.
fn show(x: f64) -> String {
    if !x.is_finite() || x.abs() >= 1e15 {
        return format!("{x:e}");
    }
    let t = format!("{x:.6}");
    let t = t.trim_end_matches('0').trim_end_matches('.');
    if t == "-0" { "0".into() } else { t.into() }
}

fn check_range(db: &Database, logical: &str, b: &Binding) -> Result<(), MappingError> {
    let Some(&(_, need_lo, need_hi)) = LOGICAL_RANGES.iter().find(|(l, _, _)| *l == logical) else {
        return Ok(());
    };
    let m = &db.messages()[b.message];
    let s = &m.signals[b.signal];
    let (lo, hi) = runtime_range(s, b);
    let tol = |v: f64| 1e-9 * v.abs().max(1.0);
    if lo <= need_lo + tol(need_lo) && hi >= need_hi - tol(need_hi) {
        return Ok(());
    }
    let need = if need_lo == need_hi {
        format!("must hold {need_lo}")
    } else {
        format!("must cover [{need_lo}, {need_hi}]")
    };
    Err(binding_err(
        logical,
        format!(
            "signal {} of {} carries [{}, {}] in the runtime's units (its DBC range and bits \
             through scale {} / offset {}); the runtime's value {need}",
            s.name,
            m.name,
            show(lo),
            show(hi),
            b.scale,
            b.offset
        ),
    ))
}

fn nav_values(
    db: &Database,
    nav: &Binding,
    values: &BTreeMap<String, i64>,
) -> Result<NavValues, MappingError> {
    let logical = "rx.nav_command.values";
    let err = |problem: String| binding_err(logical, problem);
    if let Some(unknown) = values.keys().find(|k| !NAV_COMMANDS.contains(&k.as_str())) {
        return Err(err(format!(
            "unknown command {unknown:?} (the four are {NAV_COMMANDS:?})"
        )));
    }
    let mut out: NavValues = [0; 4];
    for (slot, name) in out.iter_mut().zip(NAV_COMMANDS) {
        *slot = *values.get(name).ok_or_else(|| {
            err(format!(
                "missing command {name:?} (exactly the four {NAV_COMMANDS:?} are needed)"
            ))
        })?;
    }
    for (i, v) in out.iter().enumerate() {
        if let Some(j) = out[..i].iter().position(|w| w == v) {
            return Err(err(format!(
                "{} and {} both have value {v}",
                NAV_COMMANDS[j], NAV_COMMANDS[i]
            )));
        }
    }
    let m = &db.messages()[nav.message];
    let s = &m.signals[nav.signal];
    for (name, &v) in NAV_COMMANDS.iter().zip(&out) {
        let value = v as f64;
        let held = match s.encode(value) {
            Ok((raw, Clamp::None)) => {
                let dbc = s.physical(raw);
                // The receive path's conversion (runtime units, then back
                // to the DBC's, rounded) must give the value again.
                let back = ((dbc * nav.scale + nav.offset - nav.offset) / nav.scale).round();
                (dbc - value).abs() <= 1e-9 * value.abs().max(1.0) && back == value
            }
            _ => false,
        };
        if !held {
            let kind = match s.kind {
                ValueKind::Unsigned => "unsigned",
                ValueKind::Signed => "signed",
                ValueKind::Float32 => "float",
                ValueKind::Float64 => "double",
            };
            let (raw_lo, raw_hi) = s.raw_range();
            return Err(err(format!(
                "{name} = {v} is not a value signal {} of {} holds ({} {kind} bits, raw \
                 {raw_lo}..={raw_hi}, factor {} / offset {}{})",
                s.name,
                m.name,
                s.size,
                s.factor,
                s.offset,
                if s.has_range() {
                    format!(", range [{}, {}]", s.min, s.max)
                } else {
                    String::new()
                }
            )));
        }
    }
    Ok(out)
}

impl VehicleMapping {
    /// Parse a mapping file and resolve it against `db`, checking every
    /// binding's meaning (see the module documentation).
    pub fn parse(text: &str, db: &Database) -> Result<VehicleMapping, MappingError> {
        if text.len() > MAX_MAPPING_BYTES {
            return Err(MappingError::TooLarge {
                bytes: text.len(),
                limit: MAX_MAPPING_BYTES,
            });
        }
        let f: MappingFile = deserialize(text)?;
        let r = |name: &str, b: &BindingFile| resolve(db, name, b);
        let t = &f.tx;
        let drive = [
            r("tx.steer", &t.steer)?,
            r("tx.throttle", &t.throttle)?,
            r("tx.brake", &t.brake)?,
            r("tx.engaged", &t.engaged)?,
            r("tx.stop_traffic_light", &t.stop_traffic_light)?,
            r("tx.stop_pedestrian", &t.stop_pedestrian)?,
            r("tx.stop_vehicle", &t.stop_vehicle)?,
        ];
        let status = [
            r("tx.guard_state", &t.guard_state)?,
            r("tx.faults", &t.faults)?,
            r("tx.tick_latency", &t.tick_latency)?,
            r("tx.deadline_misses", &t.deadline_misses)?,
        ];
        let x = &f.rx;
        let engage = match &x.engage {
            None => None,
            Some(b) => {
                let mode = match b.mode.as_deref() {
                    None | Some("button") => EngageMode::Button,
                    Some("level") => EngageMode::Level,
                    Some(other) => {
                        return Err(binding_err(
                            "rx.engage",
                            format!("mode {other:?}: \"button\" or \"level\""),
                        ));
                    }
                };
                Some((r("rx.engage", b)?, mode))
            }
        };
        let disengage = x
            .disengage
            .as_ref()
            .map(|b| r("rx.disengage", b))
            .transpose()?;
        let mut optional: Vec<(&str, Binding)> = Vec::new();
        if let Some((b, _)) = engage {
            optional.push(("rx.engage", b));
        }
        if let Some(b) = disengage {
            optional.push(("rx.disengage", b));
        }
        let rx = [
            ("rx.speed", r("rx.speed", &x.speed)?),
            ("rx.brake_pedal", r("rx.brake_pedal", &x.brake_pedal)?),
            ("rx.accel_pedal", r("rx.accel_pedal", &x.accel_pedal)?),
            (
                "rx.steer_override",
                r("rx.steer_override", &x.steer_override)?,
            ),
            ("rx.nav_command", r("rx.nav_command", &x.nav_command)?),
        ];
        for (group, bindings, names) in [
            ("drive command", &drive[..], &DRIVE_SIGNALS[..]),
            ("status", &status[..], &STATUS_SIGNALS[..]),
        ] {
            if let Some(i) = bindings
                .iter()
                .position(|b| b.message != bindings[0].message)
            {
                return Err(binding_err(
                    &format!("tx.{}", names[i]),
                    format!(
                        "the {group} signals must share one message ({} is in {}, {} in {})",
                        names[0],
                        db.messages()[bindings[0].message].name,
                        names[i],
                        db.messages()[bindings[i].message].name
                    ),
                ));
            }
        }
        let (drive_msg, status_msg) = (drive[0].message, status[0].message);
        if drive_msg == status_msg {
            return Err(binding_err(
                &format!("tx.{}", STATUS_SIGNALS[0]),
                format!(
                    "the status signals must be in another message than the drive command's \
                     (both are in {}): the runtime sends each on its own schedule",
                    db.messages()[drive_msg].name
                ),
            ));
        }
        for (name, b) in rx.iter().chain(&optional) {
            if b.message == drive_msg || b.message == status_msg {
                let which = if b.message == drive_msg {
                    "drive command"
                } else {
                    "status"
                };
                return Err(binding_err(
                    name,
                    format!(
                        "message {} is one the runtime transmits (it carries the {which}); an rx \
                         signal must be in a message the vehicle sends",
                        db.messages()[b.message].name
                    ),
                ));
            }
        }
        let tx_names = DRIVE_SIGNALS.iter().chain(&STATUS_SIGNALS);
        let tx: Vec<(String, Binding)> = tx_names
            .map(|n| format!("tx.{n}"))
            .zip(drive.iter().chain(&status).copied())
            .collect();
        let all: Vec<(&str, Binding)> = rx
            .iter()
            .chain(&optional)
            .map(|(n, b)| (*n, *b))
            .chain(tx.iter().map(|(n, b)| (n.as_str(), *b)))
            .collect();
        for (i, (name, b)) in all.iter().enumerate() {
            if let Some((other, _)) = all[..i]
                .iter()
                .find(|(_, o)| o.message == b.message && o.signal == b.signal)
            {
                let m = &db.messages()[b.message];
                return Err(binding_err(
                    name,
                    format!(
                        "signal {} of {} is already bound to {other}",
                        m.signals[b.signal].name, m.name
                    ),
                ));
            }
        }
        let mut used: Vec<usize> = all.iter().map(|(_, b)| b.message).collect();
        used.sort_unstable();
        used.dedup();
        let e2e = f.e2e.resolve(db, &used)?;
        for (name, b) in &all {
            let p = &e2e[b.message];
            let m = &db.messages()[b.message];
            for (what, i) in [("counter", p.counter), ("checksum", p.checksum)] {
                if i == Some(b.signal) {
                    return Err(binding_err(
                        name,
                        format!(
                            "signal {} of {} is the message's {what}, which the E2E layer writes; \
                             bind a data signal",
                            m.signals[b.signal].name, m.name
                        ),
                    ));
                }
            }
        }
        for (name, b) in &all {
            check_range(db, name, b)?;
        }
        let [speed, brake_pedal, accel_pedal, steer_override, nav_command] = rx.map(|(_, b)| b);
        let nav_values = nav_values(db, &nav_command, &x.nav_command.values)?;
        Ok(VehicleMapping {
            dbc: f.dbc,
            speed,
            brake_pedal,
            accel_pedal,
            steer_override,
            nav_command,
            nav_values,
            drive,
            status,
            engage: EngageInputs { engage, disengage },
            e2e,
        })
    }

    /// The end-to-end protection of message `message` (by index).
    pub fn protection(&self, message: usize) -> &Protection {
        self.e2e.get(message).unwrap_or(&Protection::NONE)
    }

    /// The CARLA code (2–5) of a raw navigation value, if it is one of the four.
    pub fn nav_code(&self, raw: i64) -> Option<u8> {
        self.nav_values
            .iter()
            .position(|&v| v == raw)
            .map(|i| 2 + i as u8)
    }

    /// The navigation signal's value (DBC units) for a CARLA code (2–5): the
    /// inverse of [`VehicleMapping::nav_code`].
    pub fn nav_value(&self, code: u8) -> Option<i64> {
        let i = usize::from(code.checked_sub(2)?);
        self.nav_values.get(i).copied()
    }

    /// The driver override signals: brake pedal, accelerator, steering (the
    /// order of the runtime's override inputs).
    pub fn overrides(&self) -> [Binding; 3] {
        [self.brake_pedal, self.accel_pedal, self.steer_override]
    }

    /// Messages the runtime receives (for kernel filters), deduplicated.
    pub fn rx_messages(&self) -> Vec<usize> {
        let mut v: Vec<usize> = [self.speed, self.nav_command]
            .into_iter()
            .chain(self.overrides())
            .chain(self.engage.engage.map(|(b, _)| b))
            .chain(self.engage.disengage)
            .map(|b| b.message)
            .collect();
        v.sort_unstable();
        v.dedup();
        v
    }

    /// The drive command's message index.
    pub fn drive_message(&self) -> usize {
        self.drive[0].message
    }

    /// The status heartbeat's message index.
    pub fn status_message(&self) -> usize {
        self.status[0].message
    }
}
