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
//! Resolution checks every name against the DBC, and then the meaning of
//! the bindings, each error naming the logical signal:
//! - **direction**: the runtime transmits exactly two messages, the drive
//!   command's (`tx.steer`, `tx.throttle`, `tx.brake`, `tx.engaged`,
//!   `tx.stop_*`) and the status's (`tx.guard_state`, `tx.faults`,
//!   `tx.tick_latency`, `tx.deadline_misses`); each group shares one message,
//!   the two are different messages, and no `rx.*` binding may be in either
//!   (the vehicle sends what the runtime reads);
//! - **one binding per signal**: no two logical signals on one DBC signal,
//!   none on the message's counter or checksum (the E2E layer writes them),
//!   no `tx.*` on a multiplexor or multiplexed signal (the runtime's frames
//!   do not set a multiplexor);
//! - **conversion**: `scale` finite and non-zero, `offset` finite; `values`
//!   only on `rx.nav_command`, where it must name exactly the four commands
//!   with distinct values, each of which the signal holds exactly (its bits,
//!   sign and `[min, max]`: encoded without a clamp, decoded back the same,
//!   and read back through `scale` and `offset` as the receive path does);
//! - **range**: what the signal can carry (its DBC `[min, max]` when given,
//!   intersected with what its bits hold), through `scale` and `offset`,
//!   must cover the logical signal's range in the runtime's units, see
//!   [`LOGICAL_RANGES`]: steer [−1, 1]; throttle, brake and the flags
//!   [0, 1]; the guard state [0, 3]; the fault field [0, 65535] (its 16
//!   bits: a clamped bit field would report faults that are not there);
//!   speed, tick latency and deadline misses have no upper bound the
//!   runtime can require, and must hold 0 (a stopped vehicle, no latency, no
//!   miss); a larger value is clamped by the codec and reported.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::database::Database;
use crate::layout::{Clamp, CodecError, MessageLayout, Multiplex, Role, SignalLayout, ValueKind};

/// The largest mapping text [`VehicleMapping::parse`] takes, bytes (1 MiB;
/// the shipped mappings are 2 KiB).
pub const MAX_MAPPING_BYTES: usize = 1024 * 1024;

/// The range each logical signal takes in the runtime's units, which its
/// binding must be able to carry: `(logical, low, high)`. `rx.nav_command`
/// is checked by its `values` instead.
pub const LOGICAL_RANGES: [(&str, f64, f64); 15] = [
    ("rx.speed", 0.0, 0.0),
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

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct MappingFile {
    #[serde(default)]
    dbc: Option<String>,
    rx: RxFile,
    tx: TxFile,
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
    let (mi, m): (usize, &MessageLayout) = db
        .by_name(&b.message)
        .ok_or_else(|| err(format!("the DBC has no message {:?}", b.message)))?;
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
    let s = &m.signals[si];
    let what = match s.role {
        Role::Counter => Some("counter"),
        Role::Checksum => Some("checksum"),
        Role::Data => None,
    };
    if let Some(what) = what {
        return Err(err(format!(
            "signal {} of {} is the message's {what}, which the E2E layer writes; bind a data signal",
            s.name, m.name
        )));
    }
    if logical.starts_with("tx.") && s.multiplex != Multiplex::Plain {
        return Err(err(format!(
            "signal {} of {} is multiplexed or the multiplexor; the runtime's frames do not set a multiplexor",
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
        let de = toml::Deserializer::parse(text).map_err(|e| MappingError::Parse(e.to_string()))?;
        let f: MappingFile = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner().to_string();
            MappingError::Parse(if path == "." || path.is_empty() {
                inner
            } else {
                format!("{path}: {inner}")
            })
        })?;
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
        for (name, b) in &rx {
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
        })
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
