//! End-to-end protection: message counters and checksums, generated on
//! transmit and checked on receive, with every rejected frame counted by
//! reason.
//!
//! Owns the checksum schemes ([`Scheme`]), a message's protection
//! ([`Protection`]: scheme, checksum and counter signals, counter step, the
//! lost-frame tolerance, a scheme's per-message constants) and the counter
//! tolerance. No allocation, no clock, no I/O, never panics.
//!
//! **Schemes.** Real vehicle families each protect their frames their own
//! way; the mapping chooses one per message (default AUTOSAR E2E P1). Each
//! is written from the published algorithm or from the behaviour of
//! opendbc's implementation (read for the facts, written here anew) and
//! tested against frames of opendbc's packer. "The payload" below is the
//! frame's bytes **without the checksum's own byte(s)** (for the nibble
//! sums, with the checksum's bits zeroed), in order; where opendbc hard-codes
//! the checksum's position (Toyota's last byte, Subaru's first) this is the
//! same thing for every message of those DBCs.
//!
//! | scheme | checksum | computed |
//! |---|---|---|
//! | `autosar_p1` | byte | CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xor 0xFF; check 0x4B) over the data ID (CAN ID's low byte, then its next) and the payload |
//! | `toyota` | byte | (length + every byte of the CAN ID + Σ payload) mod 256 |
//! | `honda` | 4 bits | 8 − (Σ nibbles of the CAN ID + Σ payload nibbles), +3 for an extended ID, mod 16 |
//! | `vw_mqb` | byte | CRC-8 AUTOSAR (poly 0x2F, init 0xFF, xor 0xFF; check 0xDF) over the payload, then the message's magic byte for the frame's counter value (`magic`, 16 values, from the mapping) |
//! | `xor` | byte | XOR of the payload (VW PQ) |
//! | `hyundai_crc8` | byte | CRC-8 poly 0x1D, init 0x22, xor 0xDF (check 0x1E) over the payload (Hyundai / Kia classic, LKAS11 and FCA11 on newer cars) |
//! | `hyundai_nibble` | 4 bits | (16 − Σ payload nibbles mod 16) mod 16 (Hyundai / Kia classic: CLU11, TCS13, SCC12…) |
//! | `hyundai_canfd` | 16 bits | CRC-16 XMODEM (poly 0x1021, init 0) over the payload, then the CAN ID's low byte and next byte, XOR a constant of the length (8: 0x5F29, 16: 0x041D, 24: 0x819D, 32: 0x9F5B; others none) |
//! | `subaru` | byte | (every byte of the CAN ID + Σ payload) mod 256 |
//! | `tesla` | byte | (CAN ID's low byte + next byte + Σ payload) mod 256 |
//! | `chrysler` | byte | CRC-8 SAE J1850 over the payload (no data ID) |
//!
//! A "byte" checksum must be an unsigned 8-bit signal on a byte boundary; a
//! 16-bit one two whole bytes; a 4-bit one any 4 bits. Per-message quirks
//! of a vehicle beyond these (Hyundai's 0x386 bit count, GM's per-message
//! formulas) are not schemes here.
//!
//! **Counter**: steps by `step` (default 1) per frame, modulo 2^bits. On
//! receive, with `d = (counter − previous) mod 2^bits`:
//! - `d = step`: accepted;
//! - `d = k × step`, `2 ≤ k ≤ 1 + max_lost`: accepted, and counted as
//!   `k − 1` lost frames (`max_lost` default 1: one missing frame is
//!   tolerated);
//! - `d = 0`: rejected as a frozen counter (the previous value is kept, so a
//!   counter stuck at one value keeps being rejected);
//! - otherwise: rejected as a jump, and the checker resynchronises on the new
//!   value (the next frame that steps from it is accepted).
//!
//! The first frame, and the first after [`CounterCheck::reset`] (the runtime
//! calls it when a message timed out), is accepted as a resynchronisation.

use crc::{Algorithm, CRC_8_AUTOSAR, CRC_8_SAE_J1850, CRC_16_XMODEM, Crc};

use crate::layout::{ByteOrder, MAX_PAYLOAD, MessageLayout, SignalLayout, ValueKind};

const CRC8: Crc<u8> = Crc::<u8>::new(&CRC_8_SAE_J1850);
const CRC8_AUTOSAR: Crc<u8> = Crc::<u8>::new(&CRC_8_AUTOSAR);
const CRC16_XMODEM: Crc<u16> = Crc::<u16>::new(&CRC_16_XMODEM);
/// Hyundai / Kia's CRC-8 (the J1850 polynomial with its own init and xor).
const CRC8_HYUNDAI_ALG: Algorithm<u8> = Algorithm {
    width: 8,
    poly: 0x1D,
    init: 0x22,
    refin: false,
    refout: false,
    xorout: 0xDF,
    check: 0x1E,
    residue: 0x00,
};
const CRC8_HYUNDAI: Crc<u8> = Crc::<u8>::new(&CRC8_HYUNDAI_ALG);

/// A checksum algorithm.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scheme {
    /// No checksum is checked or written (a counter still is).
    None,
    /// AUTOSAR E2E Profile 1 (CRC-8 SAE J1850 with the data ID).
    AutosarP1,
    /// Toyota's byte sum.
    Toyota,
    /// Honda's nibble sum.
    Honda,
    /// Volkswagen MQB / MEB: CRC-8 AUTOSAR with a per-message magic byte.
    VwMqb,
    /// XOR of the bytes (Volkswagen PQ).
    Xor,
    /// Hyundai / Kia classic CRC-8.
    HyundaiCrc8,
    /// Hyundai / Kia classic nibble sum.
    HyundaiNibble,
    /// Hyundai / Kia CAN FD CRC-16.
    HyundaiCanFd,
    /// Subaru (global platform) byte sum.
    Subaru,
    /// Tesla byte sum.
    Tesla,
    /// Chrysler / FCA CRC-8.
    Chrysler,
}

/// The shape of checksum signal a scheme writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// No checksum.
    Nothing,
    /// An unsigned 8-bit signal on a byte boundary.
    Byte,
    /// An unsigned 4-bit signal.
    Nibble,
    /// An unsigned 16-bit signal on two whole bytes.
    Word,
}

impl Scheme {
    /// Every scheme, in the order of the module's table.
    pub const ALL: [Scheme; 12] = [
        Scheme::None,
        Scheme::AutosarP1,
        Scheme::Toyota,
        Scheme::Honda,
        Scheme::VwMqb,
        Scheme::Xor,
        Scheme::HyundaiCrc8,
        Scheme::HyundaiNibble,
        Scheme::HyundaiCanFd,
        Scheme::Subaru,
        Scheme::Tesla,
        Scheme::Chrysler,
    ];

    /// The scheme's name in mapping files and on the command line.
    pub const fn name(self) -> &'static str {
        match self {
            Scheme::None => "none",
            Scheme::AutosarP1 => "autosar_p1",
            Scheme::Toyota => "toyota",
            Scheme::Honda => "honda",
            Scheme::VwMqb => "vw_mqb",
            Scheme::Xor => "xor",
            Scheme::HyundaiCrc8 => "hyundai_crc8",
            Scheme::HyundaiNibble => "hyundai_nibble",
            Scheme::HyundaiCanFd => "hyundai_canfd",
            Scheme::Subaru => "subaru",
            Scheme::Tesla => "tesla",
            Scheme::Chrysler => "chrysler",
        }
    }

    /// The scheme named `name`.
    pub fn parse(name: &str) -> Option<Scheme> {
        Scheme::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The names of every scheme, for error messages.
    pub fn names() -> String {
        Scheme::ALL.map(Scheme::name).join(", ")
    }

    /// The checksum signal the scheme writes.
    pub const fn shape(self) -> Shape {
        match self {
            Scheme::None => Shape::Nothing,
            Scheme::Honda | Scheme::HyundaiNibble => Shape::Nibble,
            Scheme::HyundaiCanFd => Shape::Word,
            _ => Shape::Byte,
        }
    }
}

/// The bytes a checksum signal occupies (`[first, last]`), when it is
/// whole bytes: 8 bits from a byte boundary, or 16 from one (Intel: the
/// start byte and the next; Motorola: the same two, most significant first).
fn whole_bytes(s: &SignalLayout) -> Option<(usize, usize)> {
    let aligned = match s.byte_order {
        ByteOrder::Intel => s.start_bit.is_multiple_of(8),
        ByteOrder::Motorola => s.start_bit % 8 == 7,
    };
    let first = usize::from(s.start_bit / 8);
    match (aligned, s.size) {
        (true, 8) => Some((first, first)),
        (true, 16) => Some((first, first + 1)),
        _ => None,
    }
}

/// Whether a signal can hold a scheme's checksum; the error says why not.
pub fn fits(scheme: Scheme, s: &SignalLayout) -> Result<(), String> {
    let shape = scheme.shape();
    let ok = s.kind == ValueKind::Unsigned
        && match shape {
            Shape::Nothing => true,
            Shape::Byte => s.size == 8 && whole_bytes(s).is_some(),
            Shape::Word => s.size == 16 && whole_bytes(s).is_some(),
            Shape::Nibble => s.size == 4,
        };
    if ok {
        return Ok(());
    }
    let want = match shape {
        Shape::Nothing => "",
        Shape::Byte => "an unsigned 8-bit signal on a byte boundary",
        Shape::Word => "an unsigned 16-bit signal on two whole bytes",
        Shape::Nibble => "an unsigned 4-bit signal",
    };
    Err(format!(
        "scheme {} writes its checksum into {want}; {} is {} bits at {}|{}@{}",
        scheme.name(),
        s.name,
        s.size,
        s.start_bit,
        s.size,
        if s.byte_order == ByteOrder::Intel {
            1
        } else {
            0
        },
    ))
}

/// How one message is protected: which scheme, which signals.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Protection {
    /// The checksum algorithm.
    pub scheme: Scheme,
    /// Index of the checksum signal (none: no checksum to check or write).
    pub checksum: Option<usize>,
    /// Index of the counter signal (none: no counter).
    pub counter: Option<usize>,
    /// How much the counter moves per frame (1 to 2^bits − 1).
    pub counter_step: u8,
    /// Missing frames tolerated between two accepted ones.
    pub max_lost: u8,
    /// The per-counter-value constants of [`Scheme::VwMqb`] (none: the CRC
    /// of the payload alone).
    pub magic: Option<[u8; 16]>,
}

impl Protection {
    /// No checksum and no counter.
    pub const NONE: Protection = Protection {
        scheme: Scheme::None,
        checksum: None,
        counter: None,
        counter_step: 1,
        max_lost: 1,
        magic: None,
    };

    /// `scheme` on the message's own counter and checksum signals (found by
    /// name at load): refused, saying why, when the checksum signal does not
    /// fit the scheme.
    pub fn new(msg: &MessageLayout, scheme: Scheme) -> Result<Protection, String> {
        let p = Protection {
            scheme,
            checksum: if scheme == Scheme::None {
                None
            } else {
                msg.checksum
            },
            counter: msg.counter,
            ..Protection::NONE
        };
        p.validate(msg)?;
        Ok(p)
    }

    /// The default protection of a message: AUTOSAR E2E P1 on its checksum
    /// when it has one that fits, no checksum otherwise; its counter if any.
    pub fn default_for(msg: &MessageLayout) -> Protection {
        Protection::new(msg, Scheme::AutosarP1).unwrap_or(Protection {
            counter: msg.counter,
            ..Protection::NONE
        })
    }

    /// Check the protection against its message: signal indices, the
    /// checksum's shape, the counter's width and step, the magic values'
    /// counter; the error says what is wrong.
    pub fn validate(&self, msg: &MessageLayout) -> Result<(), String> {
        if let Some(i) = self.checksum {
            let s = msg
                .signals
                .get(i)
                .ok_or_else(|| format!("no checksum signal {i}"))?;
            if self.scheme == Scheme::None {
                return Err(format!(
                    "scheme none writes no checksum, but {} is named as one",
                    s.name
                ));
            }
            fits(self.scheme, s)?;
        }
        if let Some(i) = self.counter {
            let s = msg
                .signals
                .get(i)
                .ok_or_else(|| format!("no counter signal {i}"))?;
            if s.kind != ValueKind::Unsigned || s.size > 8 {
                return Err(format!(
                    "counter {} must be unsigned and at most 8 bits, not {} bits",
                    s.name, s.size
                ));
            }
            if Some(i) == self.checksum {
                return Err(format!(
                    "{} cannot be both the counter and the checksum",
                    s.name
                ));
            }
            let modulus = 1u16 << s.size;
            if self.counter_step == 0 || u16::from(self.counter_step) >= modulus {
                return Err(format!(
                    "counter step {} does not fit the {}-bit counter {} (1 to {})",
                    self.counter_step,
                    s.size,
                    s.name,
                    modulus - 1
                ));
            }
        }
        if self.magic.is_some() {
            if self.scheme != Scheme::VwMqb {
                return Err(format!(
                    "magic values are for scheme vw_mqb, not {}",
                    self.scheme.name()
                ));
            }
            if self.counter.is_none() {
                return Err(
                    "vw_mqb's magic values are chosen by the frame's counter, and the message has none"
                        .into(),
                );
            }
        }
        Ok(())
    }
}

/// The frame's bytes without the checksum's own (or, for the nibble sums,
/// with its bits zeroed), into `buf`; the number of bytes written.
fn covered(msg: &MessageLayout, p: &Protection, data: &[u8], buf: &mut [u8; MAX_PAYLOAD]) -> usize {
    let Some(cs) = p.checksum.and_then(|i| msg.signals.get(i)) else {
        let n = data.len().min(MAX_PAYLOAD);
        buf[..n].copy_from_slice(&data[..n]);
        return n;
    };
    match whole_bytes(cs) {
        Some((a, b)) if p.scheme.shape() != Shape::Nibble => {
            let mut n = 0;
            for (i, &x) in data.iter().enumerate().take(MAX_PAYLOAD) {
                if i < a || i > b {
                    buf[n] = x;
                    n += 1;
                }
            }
            n
        }
        _ => {
            let n = data.len().min(MAX_PAYLOAD);
            buf[..n].copy_from_slice(&data[..n]);
            cs.put_raw(&mut buf[..n], 0);
            n
        }
    }
}

fn nibbles(bytes: &[u8]) -> u32 {
    bytes
        .iter()
        .map(|&b| u32::from(b & 0xF) + u32::from(b >> 4))
        .sum()
}

fn id_bytes_sum(mut id: u32) -> u32 {
    let mut s = 0;
    while id != 0 {
        s += id & 0xFF;
        id >>= 8;
    }
    s
}

/// The checksum for a payload of `msg` under `p` (the checksum's own bits
/// are not covered); `None` when the protection has no checksum or the
/// payload is not the message's length.
pub fn checksum(msg: &MessageLayout, p: &Protection, data: &[u8]) -> Option<u16> {
    p.checksum?;
    if data.len() != usize::from(msg.dlc) {
        return None;
    }
    let mut buf = [0u8; MAX_PAYLOAD];
    let n = covered(msg, p, data, &mut buf);
    let body = &buf[..n];
    let id = msg.id;
    let sum = |extra: u32| -> u16 {
        ((extra + body.iter().map(|&b| u32::from(b)).sum::<u32>()) & 0xFF) as u16
    };
    Some(match p.scheme {
        Scheme::None => return None,
        Scheme::AutosarP1 => {
            let mut d = CRC8.digest();
            d.update(&[(id & 0xFF) as u8, ((id >> 8) & 0xFF) as u8]);
            d.update(body);
            u16::from(d.finalize())
        }
        Scheme::Toyota => sum(data.len() as u32 + id_bytes_sum(id)),
        Scheme::Honda => {
            let mut s = 8i64 - i64::from(nibbles(&id.to_be_bytes()) + nibbles(body));
            if msg.extended {
                s += 3;
            }
            (s.rem_euclid(16)) as u16
        }
        Scheme::VwMqb => {
            let mut d = CRC8_AUTOSAR.digest();
            d.update(body);
            if let Some(magic) = p.magic {
                let c = counter(msg, p, data).unwrap_or(0);
                d.update(&[magic[usize::from(c & 0xF)]]);
            }
            u16::from(d.finalize())
        }
        Scheme::Xor => u16::from(body.iter().fold(0u8, |a, &b| a ^ b)),
        Scheme::HyundaiCrc8 => u16::from(CRC8_HYUNDAI.checksum(body)),
        Scheme::HyundaiNibble => ((16 - nibbles(body) % 16) % 16) as u16,
        Scheme::HyundaiCanFd => {
            let mut d = CRC16_XMODEM.digest();
            d.update(body);
            d.update(&[(id & 0xFF) as u8, ((id >> 8) & 0xFF) as u8]);
            let crc = d.finalize();
            crc ^ match data.len() {
                8 => 0x5F29,
                16 => 0x041D,
                24 => 0x819D,
                32 => 0x9F5B,
                _ => 0,
            }
        }
        Scheme::Subaru => sum(id_bytes_sum(id)),
        Scheme::Tesla => sum((id & 0xFF) + ((id >> 8) & 0xFF)),
        Scheme::Chrysler => u16::from(CRC8.checksum(body)),
    })
}

/// The checksum verdict of a received payload of `msg`: `None` when the
/// protection has no checksum, else whether the stored value matches (a
/// payload of the wrong length never does).
pub fn checksum_ok(msg: &MessageLayout, p: &Protection, data: &[u8]) -> Option<bool> {
    let ci = p.checksum?;
    let stored = msg.signals.get(ci)?.raw(data);
    Some(checksum(msg, p, data).is_some_and(|c| u64::from(c) == stored))
}

/// The counter value of a payload of `msg`, if the protection has a counter.
pub fn counter(msg: &MessageLayout, p: &Protection, data: &[u8]) -> Option<u8> {
    p.counter
        .and_then(|ci| msg.signals.get(ci))
        .map(|s| s.raw(data) as u8)
}

/// Write `counter` (if the protection has one; its low bits) and then the
/// checksum (if any). A payload of the wrong length is left alone.
pub fn protect(msg: &MessageLayout, p: &Protection, data: &mut [u8], counter: u8) {
    if usize::from(msg.dlc) != data.len() {
        return;
    }
    if let Some(s) = p.counter.and_then(|i| msg.signals.get(i)) {
        s.put_raw(data, u64::from(counter) & ((1u64 << s.size) - 1));
    }
    if let Some(s) = p.checksum.and_then(|i| msg.signals.get(i))
        && let Some(c) = checksum(msg, p, data)
    {
        s.put_raw(data, u64::from(c));
    }
}

/// The counter checker for a message's protection, if it has a counter.
pub fn counter_check(msg: &MessageLayout, p: &Protection) -> Option<CounterCheck> {
    let s = msg.signals.get(p.counter?)?;
    Some(CounterCheck::with_step(s.size, p.counter_step, p.max_lost))
}

/// Why a received frame was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reject {
    /// No message with this ID in the DBC (or not one the runtime reads).
    UnknownId,
    /// The frame's length differs from the message's, or it is a classic
    /// frame of a CAN FD message (or the reverse).
    WrongDlc,
    /// The checksum does not match.
    BadChecksum,
    /// The counter did not move.
    CounterFrozen,
    /// The counter jumped by more than the tolerance.
    CounterJump,
    /// A value the frame carries is outside what the receiver accepts (a
    /// speed beyond its plausible range, or one no f32 can hold).
    OutOfRange,
}

impl Reject {
    /// Every reason, in counting order.
    pub const ALL: [Reject; 6] = [
        Reject::UnknownId,
        Reject::WrongDlc,
        Reject::BadChecksum,
        Reject::CounterFrozen,
        Reject::CounterJump,
        Reject::OutOfRange,
    ];

    /// A short name for logs and reports.
    pub const fn name(self) -> &'static str {
        match self {
            Reject::UnknownId => "unknown_id",
            Reject::WrongDlc => "wrong_dlc",
            Reject::BadChecksum => "bad_checksum",
            Reject::CounterFrozen => "counter_frozen",
            Reject::CounterJump => "counter_jump",
            Reject::OutOfRange => "out_of_range",
        }
    }
}

/// Rejected frames by reason, and frames lost according to counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RejectCounts {
    counts: [u64; Reject::ALL.len()],
    /// Frames missing between accepted ones (counter steps of 2 or more).
    pub lost: u64,
}

impl RejectCounts {
    /// Count one rejection.
    pub fn add(&mut self, reason: Reject) {
        let i = Reject::ALL.iter().position(|r| *r == reason).unwrap_or(0);
        self.counts[i] = self.counts[i].saturating_add(1);
    }

    /// Rejections for `reason`.
    pub fn get(&self, reason: Reject) -> u64 {
        Reject::ALL
            .iter()
            .position(|r| *r == reason)
            .map_or(0, |i| self.counts[i])
    }

    /// All rejections.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }
}

/// Counter state of one received message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CounterCheck {
    previous: Option<u8>,
    bits: u8,
    step: u8,
    max_lost: u8,
}

/// The outcome of a counter check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CounterStep {
    /// Accepted; `lost` frames were missing before it.
    Accepted {
        /// Frames missing since the previous one.
        lost: u8,
    },
    /// Rejected.
    Rejected(Reject),
}

impl CounterCheck {
    /// A checker for a `bits`-wide counter tolerating `max_lost` missing frames.
    pub const fn new(bits: u8, max_lost: u8) -> CounterCheck {
        CounterCheck::with_step(bits, 1, max_lost)
    }

    /// A checker for a `bits`-wide counter moving by `step` per frame (a
    /// step of 0 is taken as 1), tolerating `max_lost` missing frames.
    pub const fn with_step(bits: u8, step: u8, max_lost: u8) -> CounterCheck {
        CounterCheck {
            previous: None,
            bits,
            step: if step == 0 { 1 } else { step },
            max_lost,
        }
    }

    /// Forget the previous value: the next frame resynchronises.
    pub fn reset(&mut self) {
        self.previous = None;
    }

    /// Check a received counter value (bits above the counter's width are ignored).
    pub fn check(&mut self, counter: u8) -> CounterStep {
        let modulus = 1u16 << self.bits.clamp(1, 8);
        let counter = (u16::from(counter) % modulus) as u8;
        let Some(prev) = self.previous else {
            self.previous = Some(counter);
            return CounterStep::Accepted { lost: 0 };
        };
        let d = (u16::from(counter) + modulus - u16::from(prev)) % modulus;
        let step = u16::from(self.step) % modulus;
        if d == 0 {
            return CounterStep::Rejected(Reject::CounterFrozen);
        }
        self.previous = Some(counter);
        // The frames this one is after the previous: d = k × step (mod 2^bits)
        // for the smallest k ≥ 1 up to the tolerance.
        let mut reach = 0u16;
        for k in 1..=1 + u16::from(self.max_lost) {
            reach = (reach + step) % modulus;
            if reach == d {
                return CounterStep::Accepted {
                    lost: (k - 1) as u8,
                };
            }
        }
        CounterStep::Rejected(Reject::CounterJump)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::database::Database;

    /// A one-message DBC: `id`, `len` bytes, a checksum signal and a counter.
    fn message(id: u32, len: usize, checksum: &str, counter: &str) -> MessageLayout {
        let text = format!(
            "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\nBO_ {id} M: {len} A\n \
             SG_ CHECKSUM : {checksum} (1,0) [0|0] \"\" A\n SG_ COUNTER : {counter} (1,0) [0|0] \"\" A\n"
        );
        let db = Database::parse(&text).unwrap();
        assert!(db.skipped().is_empty(), "{:?}", db.skipped());
        db.messages()[0].clone()
    }

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    #[test]
    fn crc_check_values() {
        assert_eq!(CRC8_AUTOSAR.checksum(b"123456789"), 0xDF);
        assert_eq!(CRC8_HYUNDAI.checksum(b"123456789"), 0x1E);
        assert_eq!(CRC16_XMODEM.checksum(b"123456789"), 0x31C3);
    }

    /// Vectors computed with opendbc 0.3.1's own functions (toyota_checksum,
    /// honda_checksum, volkswagen_mqb_meb_checksum with HCA_01's constants,
    /// xor_checksum, subaru_checksum, tesla_checksum, chrysler_checksum,
    /// hkg_can_fd_checksum, hyundai_checksum) on payloads with the checksum
    /// zeroed; each layout is the real message's.
    #[test]
    fn each_scheme_matches_opendbcs_vectors() {
        let cases: [(Scheme, MessageLayout, &str, u16); 10] = [
            (
                Scheme::Toyota,
                message(0x2E4, 8, "63|8@0+", "6|6@0+"),
                "52f22665a60c1200",
                0x81,
            ),
            (
                Scheme::Honda,
                message(0xE4, 5, "35|4@0+", "37|2@0+"),
                "89185d9500",
                0xC,
            ),
            (
                Scheme::VwMqb,
                message(0x126, 8, "0|8@1+", "8|4@1+"),
                "00853609166f6b11",
                0xFA,
            ),
            (
                Scheme::Xor,
                message(0xD2, 8, "0|8@1+", "8|4@1+"),
                "00178d6c0fd3901f",
                0xA5,
            ),
            (
                Scheme::Subaru,
                message(0x122, 8, "0|8@1+", "8|4@1+"),
                "0039a1a095f20f93",
                0xC6,
            ),
            (
                Scheme::Tesla,
                message(0x488, 8, "24|8@1+", "16|4@1+"),
                "95650c00380b8edb",
                0x3E,
            ),
            (
                Scheme::Chrysler,
                message(0x292, 8, "63|8@0+", "39|4@0+"),
                "224a6b248a1e9200",
                0xDF,
            ),
            (
                Scheme::HyundaiCanFd,
                message(0x50, 16, "0|16@1+", "16|8@1+"),
                "0000ae2e1a9492a3305f188cb610900f",
                0x3FB8,
            ),
            (
                Scheme::HyundaiCanFd,
                message(0x51, 32, "0|16@1+", "16|8@1+"),
                "00007fae886dc6507795ec745c4c3fcb2eb2c73e14934c867ee057ba72499bfa",
                0x883E,
            ),
            (
                Scheme::HyundaiCrc8,
                message(0x340, 8, "48|8@1+", "36|4@1+"),
                "121e836b2ac10026",
                0x62,
            ),
        ];
        for (scheme, m, payload, want) in cases {
            let mut p = Protection::new(&m, scheme).unwrap();
            if scheme == Scheme::VwMqb {
                p.magic = Some([0xDA; 16]);
            }
            let data = hex(payload);
            assert_eq!(checksum(&m, &p, &data), Some(want), "{}", scheme.name());
            // Written, then verified; one flipped data bit is refused.
            let mut framed = data.clone();
            let c = counter(&m, &p, &data).unwrap();
            protect(&m, &p, &mut framed, c);
            assert_eq!(framed, {
                let mut d = data.clone();
                m.signals[p.checksum.unwrap()].put_raw(&mut d, u64::from(want));
                d
            });
            assert_eq!(
                checksum_ok(&m, &p, &framed),
                Some(true),
                "{}",
                scheme.name()
            );
        }
    }

    #[test]
    fn the_checksum_signal_must_fit_the_scheme() {
        let nibble = message(0xE4, 5, "35|4@0+", "37|2@0+");
        assert!(Protection::new(&nibble, Scheme::Honda).is_ok());
        let e = Protection::new(&nibble, Scheme::AutosarP1).unwrap_err();
        assert!(e.contains("scheme autosar_p1 writes its checksum into an unsigned 8-bit signal on a byte boundary; CHECKSUM is 4 bits"), "{e}");
        let byte = message(0x2E4, 8, "63|8@0+", "6|6@0+");
        assert!(
            Protection::new(&byte, Scheme::HyundaiCanFd)
                .unwrap_err()
                .contains("16-bit")
        );
        assert!(
            Protection::new(&byte, Scheme::Honda)
                .unwrap_err()
                .contains("4-bit")
        );
        // A default that does not fit leaves the checksum unchecked.
        assert_eq!(Protection::default_for(&nibble).checksum, None);
        assert_eq!(Protection::default_for(&nibble).counter, nibble.counter);
        let bad_step = Protection {
            counter_step: 4,
            ..Protection::new(&nibble, Scheme::Honda).unwrap()
        };
        assert!(
            bad_step
                .validate(&nibble)
                .unwrap_err()
                .contains("does not fit the 2-bit counter")
        );
        let magic = Protection {
            magic: Some([0; 16]),
            ..Protection::new(&byte, Scheme::Toyota).unwrap()
        };
        assert!(
            magic
                .validate(&byte)
                .unwrap_err()
                .contains("for scheme vw_mqb")
        );
        for s in Scheme::ALL {
            assert_eq!(Scheme::parse(s.name()), Some(s));
        }
        assert_eq!(Scheme::parse("bogus"), None);
    }

    #[test]
    fn counters_with_a_step() {
        let mut c = CounterCheck::with_step(4, 2, 1);
        assert_eq!(c.check(0), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(2), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(6), CounterStep::Accepted { lost: 1 });
        assert_eq!(c.check(7), CounterStep::Rejected(Reject::CounterJump));
        assert_eq!(c.check(9), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(9), CounterStep::Rejected(Reject::CounterFrozen));
        assert_eq!(c.check(11), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(13), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(15), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(1), CounterStep::Accepted { lost: 0 }); // wraps
    }

    mod props {
        use super::*;
        use proptest::prelude::*;

        fn layouts() -> Vec<(Scheme, MessageLayout)> {
            vec![
                (Scheme::AutosarP1, message(0x1A0, 4, "0|8@1+", "8|4@1+")),
                (Scheme::Toyota, message(0x2E4, 5, "39|8@0+", "6|6@0+")),
                (
                    Scheme::Honda,
                    message(0x18DAB0F1 | 0x8000_0000, 8, "59|4@0+", "61|2@0+"),
                ),
                (Scheme::VwMqb, message(0x126, 8, "0|8@1+", "8|4@1+")),
                (Scheme::Xor, message(0xD2, 3, "0|8@1+", "8|4@1+")),
                (Scheme::HyundaiCrc8, message(0x340, 8, "48|8@1+", "36|4@1+")),
                (
                    Scheme::HyundaiNibble,
                    message(0x260, 8, "56|4@1+", "60|2@1+"),
                ),
                (
                    Scheme::HyundaiCanFd,
                    message(0x50, 64, "0|16@1+", "16|8@1+"),
                ),
                (
                    Scheme::HyundaiCanFd,
                    message(0x51, 20, "0|16@1+", "16|8@1+"),
                ),
                (Scheme::Subaru, message(0x122, 8, "0|8@1+", "8|4@1+")),
                (Scheme::Tesla, message(0x488, 8, "24|8@1+", "16|4@1+")),
                (Scheme::Chrysler, message(0x292, 8, "63|8@0+", "39|4@0+")),
            ]
        }

        proptest! {
            /// Any payload, protected, verifies; any single bit flipped
            /// outside the checksum is refused, under every scheme.
            #[test]
            fn protected_frames_verify_and_one_flipped_bit_never_does(
                pick in any::<prop::sample::Index>(),
                noise in proptest::collection::vec(any::<u8>(), 64),
                counter_value in any::<u8>(),
                flip in any::<prop::sample::Index>(),
                magic in any::<[u8; 16]>(),
            ) {
                let all = layouts();
                let (scheme, m) = &all[pick.index(all.len())];
                let mut p = Protection::new(m, *scheme).unwrap();
                if *scheme == Scheme::VwMqb {
                    p.magic = Some(magic);
                }
                let mut data = noise[..usize::from(m.dlc)].to_vec();
                protect(m, &p, &mut data, counter_value);
                prop_assert_eq!(checksum_ok(m, &p, &data), Some(true));
                let cs: Vec<usize> = m.signals[p.checksum.unwrap()].bit_positions(data.len()).unwrap().collect();
                // Under vw_mqb the counter also picks the magic byte that
                // ends the CRC, so a flipped counter bit changes two inputs
                // and collides with probability 1/256 for random magic
                // values (a CI run found one: counter 7 -> 15 with magic
                // 183 -> 218). That is the scheme, not a codec fault; the
                // counter check refuses such a frame as a jump. Only the
                // other bits are claimed to fail the checksum.
                let counter_bits: Vec<usize> = match (*scheme, p.counter) {
                    (Scheme::VwMqb, Some(c)) => m.signals[c].bit_positions(data.len()).unwrap().collect(),
                    _ => Vec::new(),
                };
                let others: Vec<usize> = (0..8 * data.len())
                    .filter(|b| !cs.contains(b) && !counter_bits.contains(b))
                    .collect();
                let bit = others[flip.index(others.len())];
                data[bit / 8] ^= 1 << (bit % 8);
                prop_assert_eq!(checksum_ok(m, &p, &data), Some(false), "bit {}", bit);
                // A payload of another length never verifies, never panics.
                prop_assert_eq!(checksum_ok(m, &p, &data[1..]), Some(false));
            }
        }
    }

    /// The case a CI run found: under vw_mqb a flipped counter bit can
    /// leave the CRC valid, because the counter picks the magic byte too.
    /// The checksum cannot see it; the counter check refuses the jump.
    #[test]
    fn vw_mqb_counter_flip_can_collide_and_the_counter_refuses_it() {
        let m = message(0x126, 8, "0|8@1+", "8|4@1+");
        let mut magic = [0u8; 16];
        magic[7] = 183;
        magic[15] = 218;
        let p = Protection {
            magic: Some(magic),
            ..Protection::new(&m, Scheme::VwMqb).unwrap()
        };
        let mut data = vec![0u8; 8];
        protect(&m, &p, &mut data, 7);
        assert_eq!(checksum_ok(&m, &p, &data), Some(true));
        data[1] ^= 1 << 3; // counter 7 -> 15
        assert_eq!(checksum_ok(&m, &p, &data), Some(true));
        let mut c = CounterCheck::new(4, 1);
        assert_eq!(c.check(7), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(15), CounterStep::Rejected(Reject::CounterJump));
    }

    #[test]
    fn crc8_sae_j1850_check_value() {
        assert_eq!(CRC8.checksum(b"123456789"), 0x4B);
        // Published AUTOSAR example (SWS CRC Library, CRC8 SAE J1850):
        // 00 00 00 00 -> 0x59; F2 01 83 -> 0x37.
        assert_eq!(CRC8.checksum(&[0, 0, 0, 0]), 0x59);
        assert_eq!(CRC8.checksum(&[0xF2, 0x01, 0x83]), 0x37);
    }

    #[test]
    fn counter_tolerance() {
        let mut c = CounterCheck::new(4, 1);
        assert_eq!(c.check(14), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(15), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(0), CounterStep::Accepted { lost: 0 }); // wraps
        assert_eq!(c.check(2), CounterStep::Accepted { lost: 1 });
        assert_eq!(c.check(2), CounterStep::Rejected(Reject::CounterFrozen));
        assert_eq!(c.check(2), CounterStep::Rejected(Reject::CounterFrozen));
        assert_eq!(c.check(3), CounterStep::Accepted { lost: 0 });
        assert_eq!(c.check(9), CounterStep::Rejected(Reject::CounterJump));
        assert_eq!(c.check(10), CounterStep::Accepted { lost: 0 }); // resynchronised
        c.reset();
        assert_eq!(c.check(4), CounterStep::Accepted { lost: 0 });
        // Bits above the width are ignored (a fuzz finding: this underflowed).
        assert_eq!(c.check(0xF5), CounterStep::Accepted { lost: 0 });
        let mut wide = CounterCheck::new(4, 15);
        assert_eq!(wide.check(0), CounterStep::Accepted { lost: 0 });
        assert_eq!(wide.check(0xFF), CounterStep::Accepted { lost: 14 });
    }

    #[test]
    fn counts_by_reason() {
        let mut r = RejectCounts::default();
        r.add(Reject::BadChecksum);
        r.add(Reject::BadChecksum);
        r.add(Reject::UnknownId);
        assert_eq!(r.get(Reject::BadChecksum), 2);
        assert_eq!(r.get(Reject::UnknownId), 1);
        assert_eq!(r.get(Reject::CounterJump), 0);
        assert_eq!(r.total(), 3);
    }
}
