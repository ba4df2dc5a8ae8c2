//! `statedrive can ...`: decode, encode and read candump logs with any DBC.
//!
//! Owns the command-line side of the CAN codec (`statedrive-can`): reading
//! the DBC and log files, parsing IDs, hex and `SIGNAL=VALUE` arguments, and
//! printing JSON. Errors name the file, line, message or signal. Files are
//! read through [`statedrive::files`] (regular files only, the DBC at most
//! [`MAX_DBC_BYTES`]); a log is read line by line, each line at most
//! [`MAX_LINE_BYTES`], so neither is ever read whole from a device or a
//! FIFO. IDs and payloads are parsed strictly (digits of their base only,
//! the offending character's position named); nothing here panics on input.
//! A remote or error frame in a log is reported as such, never decoded as
//! data.

use std::collections::HashMap;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Subcommand;
use serde_json::{Map, Value, json};

use statedrive::files;
use statedrive_can::candump::{self, FrameKind, LogFrame};
use statedrive_can::database::{Database, MAX_DBC_BYTES};
use statedrive_can::e2e::{self, CounterCheck, CounterStep};
use statedrive_can::layout::{Clamp, MessageLayout};

/// The longest candump line read, bytes: a classic-CAN line is under 80
/// (a 20-digit timestamp, an interface name of at most 15, 8 ID digits, 16
/// data digits); CAN FD's longest is about 190.
pub const MAX_LINE_BYTES: usize = 512;

/// The largest payload `--data` takes: 64 bytes (CAN FD; a classic
/// message's 8 are checked against its DLC).
pub const MAX_DATA_BYTES: usize = 64;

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
    let text = files::read_to_string(path, MAX_DBC_BYTES as u64)?;
    Database::parse(&text).with_context(|| format!("{}", path.display()))
}

/// The first character of `text` (1-based position) that `ok` refuses.
fn offending(text: &str, ok: impl Fn(char) -> bool) -> Option<(usize, char)> {
    text.chars()
        .enumerate()
        .find(|&(_, c)| !ok(c))
        .map(|(i, c)| (i + 1, c))
}

/// `0x1F0` (hex digits after `0x`) or `496` (decimal digits), nothing else:
/// no sign, no spaces, at most 29 bits.
fn parse_id(text: &str) -> Result<(u32, bool)> {
    let (digits, radix, skip) = match text.strip_prefix("0x").or_else(|| text.strip_prefix("0X")) {
        Some(h) => (h, 16, 2),
        None => (text, 10, 0),
    };
    let what = if radix == 16 {
        "a hex digit"
    } else {
        "a decimal digit (hex IDs start with 0x)"
    };
    if digits.is_empty() {
        bail!("--id: {text:?} is not a CAN ID (hex like 0x1F0, or decimal)");
    }
    if let Some((at, c)) = offending(digits, |c| c.is_digit(radix)) {
        bail!(
            "--id {text:?}: character {} ({c:?}) is not {what}",
            at + skip
        );
    }
    let id = u32::from_str_radix(digits, radix)
        .ok()
        .filter(|&id| id <= 0x1FFF_FFFF)
        .with_context(|| format!("--id {text:?}: exceeds 29 bits (at most 0x1FFFFFFF)"))?;
    Ok((id, id > 0x7FF))
}

/// Hex digits, optionally separated by spaces (`00 11 22` or `001122`):
/// an even number of them, at most [`MAX_DATA_BYTES`] bytes.
fn parse_hex(text: &str) -> Result<Vec<u8>> {
    if let Some((at, c)) = offending(text, |c| c.is_ascii_hexdigit() || c == ' ') {
        bail!("--data {text:?}: character {at} ({c:?}) is not a hex digit");
    }
    let digits: String = text.chars().filter(|&c| c != ' ').collect();
    if !digits.len().is_multiple_of(2) {
        bail!(
            "--data {text:?}: {} hex digits; a payload is an even number of them",
            digits.len()
        );
    }
    if digits.len() / 2 > MAX_DATA_BYTES {
        bail!(
            "--data {text:?}: {} bytes, more than a CAN payload's {MAX_DATA_BYTES}",
            digits.len() / 2
        );
    }
    hex::decode(&digits).with_context(|| format!("--data {text:?}: not hex"))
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
            // Opened as every file (regular, non-blocking), then read line
            // by line: a log may be large, a line never is.
            let (file, _) = files::open(&log, u64::MAX)?;
            let mut reader = BufReader::new(file);
            let mut counters: HashMap<(u32, bool), CounterCheck> = HashMap::new();
            let (mut malformed, mut not_data) = (0usize, 0usize);
            let mut buf = Vec::with_capacity(MAX_LINE_BYTES + 1);
            for n in 1.. {
                buf.clear();
                (&mut reader)
                    .take(MAX_LINE_BYTES as u64 + 1)
                    .read_until(b'\n', &mut buf)
                    .with_context(|| format!("{}:{n}: cannot read", log.display()))?;
                if buf.is_empty() {
                    break;
                }
                if buf.len() > MAX_LINE_BYTES && buf.last() != Some(&b'\n') {
                    bail!(
                        "{}:{n}: line longer than {MAX_LINE_BYTES} bytes: not a candump log",
                        log.display()
                    );
                }
                let Ok(line) = std::str::from_utf8(&buf) else {
                    eprintln!("{}:{n}: not UTF-8", log.display());
                    malformed += 1;
                    continue;
                };
                if line.trim().is_empty() {
                    continue;
                }
                let frame = match candump::parse_line(line) {
                    Ok(f) => f,
                    Err(e) => {
                        eprintln!("{}:{n}: {e}", log.display());
                        malformed += 1;
                        continue;
                    }
                };
                if frame.kind != FrameKind::Data {
                    not_data += 1;
                }
                println!("{}", log_json(&db, &mut counters, n, &frame));
            }
            if not_data > 0 {
                eprintln!(
                    "{}: {not_data} remote or error frame(s): no data, not decoded",
                    log.display()
                );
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
    match frame.kind {
        FrameKind::Data => {}
        // A remote frame requests data: it carries none to decode.
        FrameKind::Remote => {
            return merge(
                head,
                json!({"error": "remote_frame", "remote": true, "dlc": frame.len}),
            );
        }
        // An error frame's ID is the error class, not a message.
        FrameKind::Error => {
            let details: String = frame.payload().iter().map(|b| format!("{b:02X}")).collect();
            return merge(
                head,
                json!({"error": "error_frame", "class": format!("{:#x}", frame.id), "details": details}),
            );
        }
    }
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
