//! The vehicle mapping: the runtime's logical signals bound to message and
//! signal names of any DBC, with unit conversion, read from TOML at start.
//!
//! Owns [`VehicleMapping`]: a vehicle with its own DBC needs a mapping file,
//! not a recompile. Each binding converts linearly, `runtime = dbc × scale +
//! offset` on receive and the inverse on transmit (km/h → m/s is `scale =
//! 1/3.6`); the navigation command maps the DBC's raw values to the four
//! commands by name. Resolution checks every name against the DBC and
//! requires the drive command's signals to share one message, and the
//! status's another. Loading allocates; reading and writing values does not.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::database::Database;
use crate::layout::{Clamp, CodecError, MessageLayout};

/// What was wrong with a mapping file.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MappingError {
    /// Not valid TOML, or an unknown or missing key (the message gives the line).
    #[error("mapping does not parse: {0}")]
    Parse(String),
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

fn resolve(db: &Database, logical: &str, b: &BindingFile) -> Result<Binding, MappingError> {
    let err = |problem: String| MappingError::Binding {
        logical: logical.into(),
        problem,
    };
    let (mi, m): (usize, &MessageLayout) = db
        .by_name(&b.message)
        .ok_or_else(|| err(format!("the DBC has no message {:?}", b.message)))?;
    let si = m
        .signal_index(&b.signal)
        .ok_or_else(|| err(format!("message {} has no signal {:?}", m.name, b.signal)))?;
    if !(b.scale.is_finite() && b.scale != 0.0 && b.offset.is_finite()) {
        return Err(err(format!(
            "scale {} / offset {} unusable",
            b.scale, b.offset
        )));
    }
    Ok(Binding {
        message: mi,
        signal: si,
        scale: b.scale,
        offset: b.offset,
    })
}

impl VehicleMapping {
    /// Parse a mapping file and resolve it against `db`.
    pub fn parse(text: &str, db: &Database) -> Result<VehicleMapping, MappingError> {
        let f: MappingFile =
            toml::from_str(text).map_err(|e| MappingError::Parse(e.to_string()))?;
        let r = |name: &str, b: &BindingFile| resolve(db, name, b);
        let nav_values = {
            let v = &f.rx.nav_command.values;
            let mut out = [2, 3, 4, 5];
            for (i, name) in ["follow_lane", "left", "right", "straight"]
                .iter()
                .enumerate()
            {
                if let Some(&raw) = v.get(*name) {
                    out[i] = raw;
                }
            }
            if let Some(unknown) = v
                .keys()
                .find(|k| !["follow_lane", "left", "right", "straight"].contains(&k.as_str()))
            {
                return Err(MappingError::Binding {
                    logical: "rx.nav_command.values".into(),
                    problem: format!("unknown command {unknown:?}"),
                });
            }
            out
        };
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
        for (group, bindings, names) in [
            ("drive command", &drive[..], &DRIVE_SIGNALS[..]),
            ("status", &status[..], &STATUS_SIGNALS[..]),
        ] {
            if let Some(i) = bindings
                .iter()
                .position(|b| b.message != bindings[0].message)
            {
                return Err(MappingError::Binding {
                    logical: format!("tx.{}", names[i]),
                    problem: format!(
                        "the {group} signals must share one message ({} is in {}, {} in {})",
                        names[0],
                        db.messages()[bindings[0].message].name,
                        names[i],
                        db.messages()[bindings[i].message].name
                    ),
                });
            }
        }
        Ok(VehicleMapping {
            dbc: f.dbc,
            speed: r("rx.speed", &f.rx.speed)?,
            brake_pedal: r("rx.brake_pedal", &f.rx.brake_pedal)?,
            accel_pedal: r("rx.accel_pedal", &f.rx.accel_pedal)?,
            steer_override: r("rx.steer_override", &f.rx.steer_override)?,
            nav_command: r("rx.nav_command", &f.rx.nav_command)?,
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
