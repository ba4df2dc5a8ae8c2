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
use statedrive_can::e2e::{self, CounterCheck, CounterStep, Protection, Scheme};
use statedrive_can::frame::CanFrame;
use statedrive_can::layout::{Clamp, MessageLayout};
use statedrive_can::mapping::{MAX_MAPPING_BYTES, parse_e2e};

/// The longest candump line read, bytes: a classic-CAN line is under 80
/// (a 20-digit timestamp, an interface name of at most 15, 8 ID digits, 16
/// data digits); CAN FD's longest is about 190.
pub const MAX_LINE_BYTES: usize = 512;

/// The largest payload `--data` takes: 64 bytes (CAN FD; a classic
/// message's 8 are checked against its DLC).
pub const MAX_DATA_BYTES: usize = 64;

/// How checksums are checked and written: a scheme for every message, or a
/// file with an `[e2e]` table as in a mapping (per-message schemes, signals,
/// VW magic values).
#[derive(clap::Args, Clone, Debug)]
pub struct E2eArg {
    /// End-to-end scheme for every message (autosar_p1, toyota, honda,
    /// vw_mqb, xor, hyundai_crc8, hyundai_nibble, hyundai_canfd, subaru,
    /// tesla, chrysler, none), or a TOML file with an `[e2e]` table.
    #[arg(long, default_value = "autosar_p1")]
    e2e: String,
}

/// `statedrive can` subcommands.
#[derive(Subcommand)]
pub enum CanCmd {
    /// Load a DBC and report it as JSON: the messages it loads (ID, length,
    /// CAN FD, signals) and those it leaves out, with the reason.
    Check {
        /// The DBC file.
        #[arg(long)]
        dbc: PathBuf,
    },
    /// Decode one frame: JSON of physical values.
    Decode {
        /// The DBC file.
        #[arg(long)]
        dbc: PathBuf,
        #[command(flatten)]
        e2e: E2eArg,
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
        #[command(flatten)]
        e2e: E2eArg,
        /// Message name.
        #[arg(long)]
        message: String,
        /// SIGNAL=VALUE (physical units); unset signals are 0 raw.
        #[arg(long = "set", value_name = "SIGNAL=VALUE")]
        set: Vec<String>,
        /// Print the frame as a candump log line (`ID##F…` for a CAN FD
        /// message) instead of the payload's hex.
        #[arg(long)]
        candump: bool,
    },
    /// Decode a candump log: one JSON line per frame.
    Log {
        /// The DBC file.
        #[arg(long)]
        dbc: PathBuf,
        #[command(flatten)]
        e2e: E2eArg,
        /// The candump -l log.
        log: PathBuf,
    },
}

fn load_dbc(path: &Path) -> Result<Database> {
    let bytes = files::read(path, MAX_DBC_BYTES as u64)?;
    let db = Database::parse_bytes(&bytes).with_context(|| format!("{}", path.display()))?;
    crate::interface::warn_skipped(&path.display().to_string(), &db);
    Ok(db)
}

/// Every message's protection under `--e2e`.
fn load_e2e(db: &Database, arg: &E2eArg) -> Result<Vec<Protection>> {
    if let Some(scheme) = Scheme::parse(&arg.e2e) {
        return Ok(db
            .messages()
            .iter()
            .map(|m| {
                Protection::new(m, scheme).unwrap_or(Protection {
                    counter: m.counter,
                    ..Protection::NONE
                })
            })
            .collect());
    }
    let path = Path::new(&arg.e2e);
    if !path.exists() {
        bail!(
            "--e2e {:?}: neither a scheme ({}) nor a file",
            arg.e2e,
            Scheme::names()
        );
    }
    let text = files::read_to_string(path, MAX_MAPPING_BYTES as u64)?;
    parse_e2e(&text, db).with_context(|| format!("--e2e {}", path.display()))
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

fn lookup(db: &Database, id: u32, extended: bool) -> Option<(usize, &MessageLayout)> {
    db.by_id(id, extended)
}

/// The `can check` report: what loaded, what was left out, what was ignored.
fn check_json(db: &Database) -> Value {
    let messages: Vec<Value> = db
        .messages()
        .iter()
        .map(|m| {
            json!({
                "message": m.name,
                "id": format!("{:#x}", m.id),
                "extended": m.extended,
                "length": m.dlc,
                "fd": m.fd,
                "brs": m.brs,
                "signals": m.signals.len(),
                "counter": m.counter.map(|i| m.signals[i].name.clone()),
                "checksum": m.checksum.map(|i| m.signals[i].name.clone()),
            })
        })
        .collect();
    let skipped: Vec<Value> = db
        .skipped()
        .iter()
        .map(|s| {
            json!({
                "message": s.message,
                "id": format!("{:#x}", s.id),
                "signal": s.signal,
                "reason": s.reason.name(),
                "problem": s.to_string(),
            })
        })
        .collect();
    let notes: Vec<Value> = db
        .notes()
        .iter()
        .map(|n| json!({"message": n.message, "problem": n.to_string()}))
        .collect();
    json!({"messages": messages, "skipped": skipped, "notes": notes})
}

/// Signals and labels of one frame as JSON, and whether its checksum holds.
fn decode_json(m: &MessageLayout, p: &Protection, data: &[u8]) -> Result<Value> {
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
    let checksum_ok = e2e::checksum_ok(m, p, data);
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
        CanCmd::Check { dbc } => {
            let db = load_dbc(&dbc)?;
            println!("{}", check_json(&db));
            Ok(())
        }
        CanCmd::Decode { dbc, e2e, id, data } => {
            let db = load_dbc(&dbc)?;
            let prot = load_e2e(&db, &e2e)?;
            let (id, extended) = parse_id(&id)?;
            let data = parse_hex(&data)?;
            let (mi, m) = lookup(&db, id, extended).with_context(|| {
                match db
                    .skipped()
                    .iter()
                    .find(|s| s.id == id && s.extended == extended)
                {
                    Some(s) => format!("{}: {s}: left out", dbc.display()),
                    None => format!("{}: no message with ID {id:#x}", dbc.display()),
                }
            })?;
            println!("{}", decode_json(m, &prot[mi], &data)?);
            Ok(())
        }
        CanCmd::Encode {
            dbc,
            e2e,
            message,
            set,
            candump,
        } => {
            let db = load_dbc(&dbc)?;
            let prot = load_e2e(&db, &e2e)?;
            let (mi, m) =
                db.by_name(&message)
                    .with_context(|| match db.skipped_named(&message) {
                        Some(s) => format!("{}: {s}: left out", dbc.display()),
                        None => format!("{}: no message named {message:?}", dbc.display()),
                    })?;
            let p = &prot[mi];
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
                if Some(i) == p.counter {
                    counter = m.signals[i].raw(&data) as u8;
                }
            }
            e2e::protect(m, p, &mut data, counter);
            if candump {
                let frame = CanFrame::for_message(m, &data)
                    .with_context(|| format!("message {}: not a frame", m.name))?;
                let mut line = String::new();
                candump::write_frame(&mut line, &frame, 0, "can0")?;
                println!("{line}");
            } else {
                let hex: String = data.iter().map(|b| format!("{b:02X}")).collect();
                println!("{hex}");
            }
            if !clamped.is_empty() {
                eprintln!("clamped to the signal's range: {}", Value::Object(clamped));
            }
            Ok(())
        }
        CanCmd::Log { dbc, e2e, log } => {
            let db = load_dbc(&dbc)?;
            let prot = load_e2e(&db, &e2e)?;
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
                println!("{}", log_json(&db, &prot, &mut counters, n, &frame));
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
    prot: &[Protection],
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
    let Some((mi, m)) = lookup(db, frame.id, frame.extended) else {
        return merge(head, json!({"error": "unknown_id"}));
    };
    let p = &prot[mi];
    if frame.fd != m.fd {
        let (was, is) = if m.fd {
            ("classic", "CAN FD")
        } else {
            ("CAN FD", "classic")
        };
        return merge(
            head,
            json!({"message": m.name, "error": "wrong_format", "frame": was, "expected": is}),
        );
    }
    match decode_json(m, p, frame.payload()) {
        Ok(mut v) => {
            if frame.fd {
                v["fd"] = json!(true);
                v["flags"] = json!(frame.flags);
            }
            if let (Some(check), Some(c)) = (
                e2e::counter_check(m, p),
                e2e::counter(m, p, frame.payload()),
            ) {
                let check = counters.entry((m.id, m.extended)).or_insert(check);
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
