//! End-to-end protection: message counters and CRC-8 checksums, generated
//! on transmit and checked on receive, with every rejected frame counted by
//! reason.
//!
//! Owns the checksum scheme and the counter tolerance. No allocation, no
//! clock, no I/O, never panics.
//!
//! **Checksum**: CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final
//! XOR 0xFF, not reflected; check value 0x4B for "123456789"), as AUTOSAR E2E
//! Profile 1 uses. It covers the message's data ID first (the CAN ID's low
//! byte, then its next byte: both bytes of the 16-bit data ID, so that a
//! frame with another ID cannot pass for this one), then every payload byte
//! except the checksum's own, in order. The checksum signal must be a whole,
//! byte-aligned byte.
//!
//! **Counter**: increments by one per frame, modulo 2^bits. On receive, with
//! `d = (counter − previous) mod 2^bits`:
//! - `d = 1`: accepted;
//! - `2 ≤ d ≤ 1 + max_lost`: accepted, and counted as lost frames
//!   (`max_lost` default 1: one missing frame is tolerated);
//! - `d = 0`: rejected as a frozen counter (the previous value is kept, so a
//!   counter stuck at one value keeps being rejected);
//! - otherwise: rejected as a jump, and the checker resynchronises on the new
//!   value (the next frame that steps by one from it is accepted).
//!
//! The first frame, and the first after [`CounterCheck::reset`] (the runtime
//! calls it when a message timed out), is accepted as a resynchronisation.

use crc::{CRC_8_SAE_J1850, Crc};

use crate::layout::MessageLayout;

const CRC8: Crc<u8> = Crc::<u8>::new(&CRC_8_SAE_J1850);

/// The checksum byte for a payload of `msg` (the checksum's own byte is skipped).
pub fn checksum(msg: &MessageLayout, data: &[u8]) -> Option<u8> {
    let cs = &msg.signals[msg.checksum?];
    let byte = usize::from(cs.start_bit / 8);
    let mut digest = CRC8.digest();
    digest.update(&[(msg.id & 0xFF) as u8, ((msg.id >> 8) & 0xFF) as u8]);
    for (i, b) in data.iter().enumerate() {
        if i != byte {
            digest.update(core::slice::from_ref(b));
        }
    }
    Some(digest.finalize())
}

/// The checksum verdict of a received payload of `msg`: `None` when the
/// message has no checksum, else whether the stored byte matches.
pub fn checksum_ok(msg: &MessageLayout, data: &[u8]) -> Option<bool> {
    let ci = msg.checksum?;
    Some(checksum(msg, data) == Some(msg.signals[ci].raw(data) as u8))
}

/// The counter value of a payload of `msg`, if the message has a counter.
pub fn counter(msg: &MessageLayout, data: &[u8]) -> Option<u8> {
    msg.counter.map(|ci| msg.signals[ci].raw(data) as u8)
}

/// Write `counter` (if the message has one) and then the checksum (if any).
pub fn protect(msg: &MessageLayout, data: &mut [u8], counter: u8) {
    if usize::from(msg.dlc) != data.len() {
        return;
    }
    if let Some(i) = msg.counter {
        let s = &msg.signals[i];
        s.put_raw(data, u64::from(counter) & ((1u64 << s.size) - 1));
    }
    if let Some(i) = msg.checksum
        && let Some(c) = checksum(msg, data)
    {
        msg.signals[i].put_raw(data, u64::from(c));
    }
}

/// Why a received frame was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reject {
    /// No message with this ID in the DBC (or not one the runtime reads).
    UnknownId,
    /// The frame's length differs from the message's DLC.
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
        CounterCheck {
            previous: None,
            bits,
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
        match d {
            0 => CounterStep::Rejected(Reject::CounterFrozen),
            1 => {
                self.previous = Some(counter);
                CounterStep::Accepted { lost: 0 }
            }
            d if d <= 1 + u16::from(self.max_lost) => {
                self.previous = Some(counter);
                CounterStep::Accepted {
                    lost: (d - 1) as u8,
                }
            }
            _ => {
                self.previous = Some(counter);
                CounterStep::Rejected(Reject::CounterJump)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
