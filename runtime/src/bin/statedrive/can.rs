//! `statedrive can ...`: decode, encode and read candump logs with any DBC.
//!
//! Owns the command-line side of the CAN codec (`statedrive-can`): reading
//! the DBC and log files, parsing IDs, hex and `SIGNAL=VALUE` arguments, and
//! printing JSON. Errors name the file, line, message or signal.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use serde_json::{Map, Value, json};

use statedrive_can::candump::{self, LogFrame};
use statedrive_can::database::Database;
use statedrive_can::e2e::{self, CounterCheck, CounterStep};
use statedrive_can::layout::{Clamp, MessageLayout};

/// `statedrive can` subcommands.
#[derive(Subcommand)]
pub enum CanCmd {
    /// Decode one frame: JSON of physical values.
    Decode {
        /// The DBC file.
        #[arg(long)]
        dbc: PathBuf,
        /// CAN ID, hex (0x1F0) or decimal; IDs above 0x7FF are extended.
        #[arg(long)]
        id: String,
        /// Payload as hex (00 11 22 or 001122).
        #[arg(long)]
        data: String,
    },
    /// Encode one message: the payload as hex. Counter and checksum are filled.
    Encode {
        /// The DBC file.
        #[arg(long)]
        dbc: PathBuf,
        /// Message name.
        #[arg(long)]
        message: String,
        /// SIGNAL=VALUE (physical units); unset signals are 0 raw.
        #[arg(long = "set", value_name = "SIGNAL=VALUE")]
        set: Vec<String>,
    },
    /// Decode a candump log: one JSON line per frame.
    Log {
        /// The DBC file.
        #[arg(long)]
        dbc: PathBuf,
        /// The candump -l log.
        log: PathBuf,
    },
}

fn load_dbc(path: &Path) -> Result<Database> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read", path.display()))?;
    Database::parse(&text).with_context(|| format!("{}", path.display()))
}

/// `0x1F0`, `1F0h`-free hex with prefix, or decimal.
fn parse_id(text: &str) -> Result<(u32, bool)> {
    let t = text.trim();
    let id = if let Some(h) = t.strip_prefix("0x").or_else(|| t.strip_prefix("0X")) {
        u32::from_str_radix(h, 16)
    } else {
        t.parse::<u32>()
    }
    .map_err(|_| anyhow::anyhow!("--id: {text:?} is not a CAN ID (hex like 0x1F0, or decimal)"))?;
    if id > 0x1FFF_FFFF {
        bail!("--id: {text:?} exceeds 29 bits");
    }
    Ok((id, id > 0x7FF))
}

fn parse_hex(text: &str) -> Result<Vec<u8>> {
    let digits: String = text.chars().filter(|c| !c.is_whitespace()).collect();
    if !digits.len().is_multiple_of(2) {
        bail!("--data: {text:?} has an odd number of hex digits");
    }
    (0..digits.len())
        .step_by(2)
        .map(|i| {
            u8::from_str_radix(&digits[i..i + 2], 16)
                .map_err(|_| anyhow::anyhow!("--data: {:?} is not hex", &digits[i..i + 2]))
        })
        .collect()
}

fn lookup(db: &Database, id: u32, extended: bool) -> Option<&MessageLayout> {
    db.by_id(id, extended).map(|(_, m)| m)
}

/// Signals and labels of one frame as JSON, and whether its checksum holds.
fn decode_json(m: &MessageLayout, data: &[u8]) -> Result<Value> {
    let mut values = vec![None; m.signals.len()];
    m.decode(data, &mut values)
        .map_err(|e| anyhow::anyhow!("message {} ({:#x}): {e}", m.name, m.id))?;
    let mut signals = Map::new();
    let mut labels = Map::new();
    for (s, v) in m.signals.iter().zip(&values) {
        if let Some(v) = v {
            signals.insert(s.name.clone(), json!(v));
            if let Some(l) = s.label(s.raw(data)) {
                labels.insert(s.name.clone(), json!(l));
            }
        }
    }
    let checksum_ok = e2e::checksum_ok(m, data);
    Ok(json!({
        "message": m.name,
        "id": format!("{:#x}", m.id),
        "extended": m.extended,
        "signals": signals,
        "labels": labels,
        "checksum_ok": checksum_ok,
    }))
}

pub fn run(cmd: CanCmd) -> Result<()> {
    match cmd {
        CanCmd::Decode { dbc, id, data } => {
            let db = load_dbc(&dbc)?;
            let (id, extended) = parse_id(&id)?;
            let data = parse_hex(&data)?;
            let m = lookup(&db, id, extended)
                .with_context(|| format!("{}: no message with ID {id:#x}", dbc.display()))?;
            println!("{}", decode_json(m, &data)?);
            Ok(())
        }
        CanCmd::Encode { dbc, message, set } => {
            let db = load_dbc(&dbc)?;
            let (_, m) = db
                .by_name(&message)
                .with_context(|| format!("{}: no message named {message:?}", dbc.display()))?;
            let mut data = vec![0u8; usize::from(m.dlc)];
            let mut counter = 0u8;
            let mut clamped = Map::new();
            for arg in &set {
                let (name, value) = arg
                    .split_once('=')
                    .with_context(|| format!("--set {arg:?}: expected SIGNAL=VALUE"))?;
                let i = m.signal_index(name).with_context(|| {
                    format!("--set {arg:?}: message {} has no signal {name:?}", m.name)
                })?;
                let v: f64 = value
                    .trim()
                    .parse()
                    .with_context(|| format!("--set {arg:?}: {value:?} is not a number"))?;
                let clamp = m
                    .encode_signal(&mut data, i, v)
                    .map_err(|e| anyhow::anyhow!("--set {arg:?}: signal {name}: {e}"))?;
                if clamp != Clamp::None {
                    clamped.insert(name.to_string(), json!(format!("{clamp:?}").to_lowercase()));
                }
                if Some(i) == m.counter {
                    counter = m.signals[i].raw(&data) as u8;
                }
            }
            e2e::protect(m, &mut data, counter);
            let hex: String = data.iter().map(|b| format!("{b:02X}")).collect();
            if clamped.is_empty() {
                println!("{hex}");
            } else {
                println!("{hex}");
                eprintln!("clamped to the signal's range: {}", Value::Object(clamped));
            }
            Ok(())
        }
        CanCmd::Log { dbc, log } => {
            let db = load_dbc(&dbc)?;
            let text = std::fs::read_to_string(&log)
                .with_context(|| format!("{}: cannot read", log.display()))?;
            let mut counters: HashMap<(u32, bool), CounterCheck> = HashMap::new();
            let mut malformed = 0usize;
            for (n, line) in text.lines().enumerate() {
                if line.trim().is_empty() {
                    continue;
                }
                let frame = match candump::parse_line(line) {
                    Ok(f) => f,
                    Err(e) => {
                        eprintln!("{}:{}: {e}", log.display(), n + 1);
                        malformed += 1;
                        continue;
                    }
                };
                println!("{}", log_json(&db, &mut counters, n + 1, &frame));
            }
            if malformed > 0 {
                bail!("{}: {malformed} malformed line(s)", log.display());
            }
            Ok(())
        }
    }
}

fn log_json(
    db: &Database,
    counters: &mut HashMap<(u32, bool), CounterCheck>,
    line: usize,
    frame: &LogFrame<'_>,
) -> Value {
    let head = json!({
        "line": line,
        "time": frame.seconds as f64 + f64::from(frame.micros) / 1e6,
        "interface": frame.interface,
        "id": format!("{:#x}", frame.id),
    });
    let Some(m) = lookup(db, frame.id, frame.extended) else {
        return merge(head, json!({"error": "unknown_id"}));
    };
    match decode_json(m, frame.payload()) {
        Ok(mut v) => {
            if let (Some(i), Some(c)) = (m.counter, e2e::counter(m, frame.payload())) {
                let bits = m.signals[i].size;
                let check = counters
                    .entry((m.id, m.extended))
                    .or_insert_with(|| CounterCheck::new(bits, 1));
                v["counter"] = match check.check(c) {
                    CounterStep::Accepted { lost: 0 } => json!("ok"),
                    CounterStep::Accepted { lost } => json!(format!("lost {lost}")),
                    CounterStep::Rejected(r) => json!(r.name()),
                };
            }
            merge(head, v)
        }
        Err(_) => merge(
            head,
            json!({"message": m.name, "error": "wrong_dlc", "dlc": frame.len, "expected": m.dlc}),
        ),
    }
}

fn merge(mut a: Value, b: Value) -> Value {
    if let (Some(a), Value::Object(b)) = (a.as_object_mut(), b) {
        a.extend(b);
    }
    a
}
