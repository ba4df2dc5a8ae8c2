//! The candump log format, as `candump -l` writes and `canplayer` reads it:
//! `(1700000000.123456) vcan0 1F0#0011223344556677`.
//!
//! Owns parsing one line into a [`LogFrame`] that borrows the interface name
//! (no allocation) and writing one back, losslessly: a line in candump's
//! canonical form (6-digit microseconds, 3 hex digits for a standard ID, 8
//! for an extended one, uppercase data) round-trips byte for byte.
//!
//! Every line is one of three kinds ([`FrameKind`]), and only a data frame
//! carries a payload to decode ([`LogFrame::data_frame`]):
//! - **data**: `123#0011…`, at most 8 bytes (16 hex digits); a CAN FD
//!   data frame is `123##<flags><data>`: one hex digit of FD flags (BRS 1,
//!   ESI 2, FDF 4, as candump writes `cf->flags`) and 0 to 64 bytes of one of
//!   the FD lengths ([`crate::frame::FD_LENGTHS`]), kept and written back as
//!   read;
//! - **remote** (RTR): `123#R` or `123#R5` (the requested length, 0 to 8):
//!   no payload ([`LogFrame::payload`] is empty), never four zero bytes;
//! - **error frame**: an 8-digit ID with the error flag `0x20000000`
//!   (`20000080#0000000000000000`, as candump logs them): the ID is the
//!   error class, the bytes its details, not a message of any DBC.
//!
//! Refused, each by its own [`LogError`]: more than 8 data bytes on a
//! classic line, an FD length that is not one, an FD flag digit above 7, an
//! FD remote or error frame (CAN FD has neither), an odd number of hex
//! digits or anything but hex after `#`, a remote length above 8, IDs of
//! other lengths or with other flag bits. Never panics.

use core::fmt;

use crate::frame::{CanFrame, is_fd_len};
use crate::layout::{MAX_DLC, MAX_PAYLOAD};

/// Largest timestamp, in seconds, whose microseconds fit in a `u64`.
pub const MAX_SECONDS: u64 = (u64::MAX - 999_999) / 1_000_000;

/// The error flag of an error frame's ID in a candump line (`CAN_ERR_FLAG`).
pub const ERROR_FLAG: u32 = 0x2000_0000;

/// What a candump line carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameKind {
    /// A data frame: the payload is its data.
    Data,
    /// A remote transmission request: no payload, `len` is the requested length.
    Remote,
    /// An error frame: the ID is the error class (without [`ERROR_FLAG`]),
    /// the payload the error's details.
    Error,
}

/// One frame of a candump log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LogFrame<'a> {
    /// Seconds since the epoch.
    pub seconds: u64,
    /// Microseconds within the second.
    pub micros: u32,
    /// Interface name (`vcan0`).
    pub interface: &'a str,
    /// CAN ID.
    pub id: u32,
    /// Whether the ID is extended (29 bits); `false` for an error frame.
    pub extended: bool,
    /// Data, remote or error frame.
    pub kind: FrameKind,
    /// A CAN FD frame (`##`).
    pub fd: bool,
    /// Its FD flags (the digit after `##`; 0 for classic frames).
    pub flags: u8,
    /// Payload length (a remote frame's requested length).
    pub len: u8,
    /// Payload (the first `len` bytes).
    pub data: [u8; MAX_PAYLOAD],
}

impl<'a> LogFrame<'a> {
    /// A received or sent data frame as a log line's frame, at `at_us` µs
    /// since the epoch, on `interface`.
    pub fn of(frame: &CanFrame, at_us: u64, interface: &'a str) -> LogFrame<'a> {
        LogFrame {
            seconds: at_us / 1_000_000,
            micros: (at_us % 1_000_000) as u32,
            interface,
            id: frame.id,
            extended: frame.extended,
            kind: FrameKind::Data,
            fd: frame.fd,
            flags: frame.flags,
            len: frame.len,
            data: frame.data,
        }
    }

    /// The payload: empty for a remote frame (its `len` is the length it
    /// requests, not data), the error's details for an error frame.
    pub fn payload(&self) -> &[u8] {
        match self.kind {
            FrameKind::Remote => &[],
            FrameKind::Data | FrameKind::Error => {
                self.data.get(..usize::from(self.len)).unwrap_or(&self.data)
            }
        }
    }

    /// The frame as a data frame to decode; `None` for a remote or error
    /// frame, which carries no message data.
    pub fn data_frame(&self) -> Option<CanFrame> {
        match self.kind {
            FrameKind::Data if self.fd => {
                CanFrame::new_fd(self.id, self.extended, self.payload(), self.flags)
            }
            FrameKind::Data => CanFrame::new(self.id, self.extended, self.payload()),
            FrameKind::Remote | FrameKind::Error => None,
        }
    }

    /// Timestamp in microseconds since the epoch (the parser refuses
    /// seconds that would overflow it).
    pub fn timestamp_us(&self) -> u64 {
        self.seconds
            .saturating_mul(1_000_000)
            .saturating_add(u64::from(self.micros))
    }
}

/// A line that is not a classic-CAN candump line; names what was wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogError {
    /// Not `(SECONDS.MICROS) IFACE FRAME`.
    Shape,
    /// The timestamp is not `digits.digits` with 1 to 6 fraction digits.
    Timestamp,
    /// The ID is not 3 or 8 hex digits, or too large, or has flag bits
    /// other than the error flag.
    Id,
    /// The data is not an even number of hex digits, or more than 8 bytes,
    /// or a remote length above 8, or a remote error frame.
    Data,
    /// A CAN FD line (`##`) whose flag digit is not 0 to 7, whose length is
    /// not an FD length, or that is a remote or error frame.
    CanFd,
}

impl fmt::Display for LogError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            LogError::Shape => "not a candump line: expected `(SECONDS.MICROS) IFACE ID#DATA`",
            LogError::Timestamp => "bad timestamp: expected `(SECONDS.MICROS)`",
            LogError::Id => {
                "bad CAN ID: expected 3 hex digits (standard, <= 0x7FF) or 8 (extended, \
                 < 0x20000000; 2xxxxxxx is an error frame)"
            }
            LogError::Data => {
                "bad data: expected an even number of hex digits, at most 8 bytes, or R \
                 with a length of 0 to 8 (a remote frame)"
            }
            LogError::CanFd => {
                "bad CAN FD frame: expected `ID##F` then hex data, F a flag digit 0 to 7 and the \
                 length one of 0-8, 12, 16, 20, 24, 32, 48, 64 bytes (no remote or error FD frames)"
            }
        })
    }
}

impl std::error::Error for LogError {}

fn hex(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'a'..=b'f' => Some(b - b'a' + 10),
        b'A'..=b'F' => Some(b - b'A' + 10),
        _ => None,
    }
}

/// Parse one candump line (a trailing newline is allowed).
pub fn parse_line(line: &str) -> Result<LogFrame<'_>, LogError> {
    let line = line.trim_end_matches(['\n', '\r']);
    let mut parts = line.split(' ').filter(|p| !p.is_empty());
    let (Some(stamp), Some(interface), Some(frame), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(LogError::Shape);
    };
    let stamp = stamp
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or(LogError::Timestamp)?;
    let (secs, frac) = stamp.split_once('.').ok_or(LogError::Timestamp)?;
    if secs.is_empty()
        || secs.len() > 19
        || !secs.bytes().all(|b| b.is_ascii_digit())
        || frac.is_empty()
        || frac.len() > 6
        || !frac.bytes().all(|b| b.is_ascii_digit())
    {
        return Err(LogError::Timestamp);
    }
    let seconds: u64 = secs.parse().map_err(|_| LogError::Timestamp)?;
    if seconds > MAX_SECONDS {
        return Err(LogError::Timestamp);
    }
    let mut micros: u32 = frac.parse().map_err(|_| LogError::Timestamp)?;
    for _ in frac.len()..6 {
        micros *= 10;
    }
    let (id_text, rest) = frame.split_once('#').ok_or(LogError::Shape)?;
    let (fd, flags, rest) = match rest.strip_prefix('#') {
        None => (false, 0, rest),
        Some(r) => {
            let mut it = r.bytes();
            let flags = it
                .next()
                .and_then(hex)
                .filter(|f| *f <= 7)
                .ok_or(LogError::CanFd)?;
            (true, flags, &r[1..])
        }
    };
    let extended = match id_text.len() {
        3 => false,
        8 => true,
        _ => return Err(LogError::Id),
    };
    let mut id = 0u32;
    for b in id_text.bytes() {
        id = (id << 4) | u32::from(hex(b).ok_or(LogError::Id)?);
    }
    let error_frame = extended && id & !0x1FFF_FFFF == ERROR_FLAG;
    if error_frame {
        id &= 0x1FFF_FFFF;
    } else if (extended && id > 0x1FFF_FFFF) || (!extended && id > 0x7FF) {
        return Err(LogError::Id);
    }
    let mut data = [0u8; MAX_PAYLOAD];
    if fd && error_frame {
        return Err(LogError::CanFd);
    }
    let (kind, len) = if fd {
        let bytes = rest.as_bytes();
        if !bytes.len().is_multiple_of(2) || !is_fd_len(bytes.len() / 2) {
            return Err(LogError::CanFd);
        }
        for (i, pair) in bytes.chunks(2).enumerate() {
            let hi = hex(pair[0]).ok_or(LogError::Data)?;
            let lo = hex(pair[1]).ok_or(LogError::Data)?;
            data[i] = (hi << 4) | lo;
        }
        (FrameKind::Data, (bytes.len() / 2) as u8)
    } else if let Some(r) = rest.strip_prefix('R') {
        let len = match r.as_bytes() {
            [] => 0,
            [d] if d.is_ascii_digit() && *d <= b'8' => d - b'0',
            _ => return Err(LogError::Data),
        };
        if error_frame {
            return Err(LogError::Data);
        }
        (FrameKind::Remote, len)
    } else {
        let bytes = rest.as_bytes();
        if bytes.len() % 2 != 0 || bytes.len() > 2 * MAX_DLC {
            return Err(LogError::Data);
        }
        for (i, pair) in bytes.chunks(2).enumerate() {
            let hi = hex(pair[0]).ok_or(LogError::Data)?;
            let lo = hex(pair[1]).ok_or(LogError::Data)?;
            data[i] = (hi << 4) | lo;
        }
        let kind = if error_frame {
            FrameKind::Error
        } else {
            FrameKind::Data
        };
        (kind, (bytes.len() / 2) as u8)
    };
    Ok(LogFrame {
        seconds,
        micros,
        interface,
        id,
        extended: extended && !error_frame,
        kind,
        fd,
        flags,
        len,
        data,
    })
}

/// Write a frame as a candump line (no newline), in candump's canonical form.
pub fn write_line(f: &mut impl fmt::Write, frame: &LogFrame<'_>) -> fmt::Result {
    write!(
        f,
        "({}.{:06}) {} ",
        frame.seconds, frame.micros, frame.interface
    )?;
    if frame.kind == FrameKind::Error {
        write!(f, "{:08X}#", (frame.id & 0x1FFF_FFFF) | ERROR_FLAG)?;
    } else if frame.extended {
        write!(f, "{:08X}#", frame.id)?;
    } else {
        write!(f, "{:03X}#", frame.id)?;
    }
    if frame.fd && frame.kind == FrameKind::Data {
        write!(f, "#{:X}", frame.flags & 0xF)?;
    } else if frame.kind == FrameKind::Remote {
        f.write_char('R')?;
        if frame.len > 0 {
            write!(f, "{}", frame.len)?;
        }
        return Ok(());
    }
    for b in frame.payload() {
        write!(f, "{b:02X}")?;
    }
    Ok(())
}

/// Write a data frame as a candump line (no newline): [`LogFrame::of`] then
/// [`write_line`].
pub fn write_frame(
    f: &mut impl fmt::Write,
    frame: &CanFrame,
    at_us: u64,
    interface: &str,
) -> fmt::Result {
    write_line(f, &LogFrame::of(frame, at_us, interface))
}

impl fmt::Display for LogFrame<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write_line(f, self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canonical_lines_round_trip_byte_for_byte() {
        for line in [
            "(1700000000.123456) vcan0 1F0#0011223344556677",
            "(1700000000.000001) can0 7FF#",
            "(0.000000) vcan1 000#FF",
            "(1700000123.999999) vcan0 1ABCDEF0#DEADBEEF",
            "(1700000000.500000) vcan0 123#R",
            "(1700000000.500000) vcan0 123#R5",
        ] {
            let f = parse_line(line).unwrap();
            assert_eq!(f.to_string(), line);
        }
    }

    #[test]
    fn fields_are_read() {
        let f = parse_line("(1700000000.123456) vcan0 1F0#0011223344556677\n").unwrap();
        assert_eq!(
            (f.seconds, f.micros, f.interface),
            (1_700_000_000, 123_456, "vcan0")
        );
        assert_eq!(
            (f.id, f.extended, f.kind, f.len),
            (0x1F0, false, FrameKind::Data, 8)
        );
        assert_eq!(f.payload(), &[0, 0x11, 0x22, 0x33, 0x44, 0x55, 0x66, 0x77]);
        assert_eq!(f.timestamp_us(), 1_700_000_000_123_456);
        let short = parse_line("(5.25) vcan0 1f0#ab").unwrap();
        assert_eq!((short.micros, short.payload()), (250_000, &[0xAB][..]));
    }

    #[test]
    fn malformed_lines_name_the_field() {
        use LogError::*;
        for (line, want) in [
            ("", Shape),
            ("(1.0) vcan0", Shape),
            ("(1.0) vcan0 123#00 extra", Shape),
            ("1.0 vcan0 123#00", Timestamp),
            ("(1) vcan0 123#00", Timestamp),
            ("(1.1234567) vcan0 123#00", Timestamp),
            ("(x.1) vcan0 123#00", Timestamp),
            // A fuzz finding: µs of this overflowed u64.
            ("(170000000000000000.123456) vcan0 1F0#00", Timestamp),
            ("(1.0) vcan0 12#00", Id),
            ("(1.0) vcan0 800#00", Id),
            ("(1.0) vcan0 G23#00", Id),
            // 0x40000000 is not a flag of a candump line (0x20000000, the
            // error flag, is: 3FFFFFFF is an error frame).
            ("(1.0) vcan0 7FFFFFFF#00", Id),
            ("(1.0) vcan0 123#0", Data),
            ("(1.0) vcan0 123#0G", Data),
            ("(1.0) vcan0 123#000102030405060708", Data),
            ("(1.0) vcan0 123#R9", Data),
            ("(1.0) vcan0 123##8", CanFd),
            ("(1.0) vcan0 123##", CanFd),
            ("(1.0) vcan0 123##G00", CanFd),
            ("(1.0) vcan0 123##1000102030405060708", CanFd),
            ("(1.0) vcan0 123##1R", CanFd),
            ("(1.0) vcan0 123##10G", Data),
            ("(1.0) vcan0 123", Shape),
        ] {
            assert_eq!(parse_line(line), Err(want), "{line:?}");
        }
    }

    #[test]
    fn fd_lines_keep_their_flags_and_lengths() {
        for n in crate::frame::FD_LENGTHS {
            let data: String = (0..n).map(|i| format!("{:02X}", i as u8)).collect();
            for flags in 0..=7u8 {
                let line = format!("(1700000000.000001) vcan0 050##{flags:X}{data}");
                let f = parse_line(&line).unwrap();
                assert_eq!((f.fd, f.flags, usize::from(f.len)), (true, flags, n));
                assert_eq!(f.to_string(), line);
                let frame = f.data_frame().unwrap();
                assert_eq!(
                    (frame.fd, frame.flags, frame.payload()),
                    (true, flags, f.payload())
                );
                assert_eq!(
                    LogFrame::of(&frame, f.timestamp_us(), "vcan0").to_string(),
                    line
                );
            }
        }
        // An FD frame of 8 bytes or fewer is still FD, never a classic line.
        let f = parse_line("(1.000000) can0 12345678##40011").unwrap();
        assert_eq!((f.fd, f.extended, f.len), (true, true, 2));
        assert_eq!(f.to_string(), "(1.000000) can0 12345678##40011");
    }

    #[test]
    fn remote_frames_carry_no_data() {
        for (line, len) in [
            ("(1700000000.500000) vcan0 123#R", 0),
            ("(1700000000.500000) vcan0 123#R4", 4),
            ("(1700000000.500000) vcan0 1ABCDEF0#R8", 8),
        ] {
            let f = parse_line(line).unwrap();
            assert_eq!((f.kind, f.len), (FrameKind::Remote, len), "{line}");
            // Never four (or any) zero bytes to decode.
            assert_eq!(f.payload(), &[] as &[u8], "{line}");
            assert_eq!(f.data_frame(), None, "{line}");
            assert_eq!(f.to_string(), line);
        }
        let data = parse_line("(1.0) vcan0 123#00000000").unwrap();
        assert_eq!(data.kind, FrameKind::Data);
        assert_eq!(
            data.data_frame(),
            Some(CanFrame::new(0x123, false, &[0; 4]).unwrap())
        );
    }

    #[test]
    fn error_frames_are_their_own_kind() {
        let line = "(1700000000.000100) vcan0 20000080#0000000000000000";
        let f = parse_line(line).unwrap();
        assert_eq!((f.kind, f.id, f.extended), (FrameKind::Error, 0x80, false));
        assert_eq!(f.payload(), &[0; 8]);
        assert_eq!(f.data_frame(), None);
        assert_eq!(f.to_string(), line);
        for (line, want) in [
            // Other flag bits are not a CAN ID.
            ("(1.0) vcan0 40000123#00", LogError::Id),
            ("(1.0) vcan0 A0000123#00", LogError::Id),
            // An error frame is not a remote frame.
            ("(1.0) vcan0 20000080#R", LogError::Data),
            // Still at most 8 bytes, and FD is FD.
            ("(1.0) vcan0 20000080#000000000000000000", LogError::Data),
            ("(1.0) vcan0 20000080##100", LogError::CanFd),
            ("(1.0) vcan0 123#R4AB", LogError::Data),
            ("(1.0) vcan0 123#1122_9", LogError::Data),
        ] {
            assert_eq!(parse_line(line), Err(want), "{line:?}");
        }
    }
}
