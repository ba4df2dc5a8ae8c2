//! A CAN or CAN FD frame by value: the unit the RX and TX paths pass around.
//!
//! Owns [`CanFrame`] (no allocation, `Copy`) and the payload lengths each
//! kind of frame may have. Never panics: a classic payload longer than 8
//! bytes, or a CAN FD payload whose length is not one of the FD lengths, is
//! refused by the constructors.

use crate::layout::{MAX_PAYLOAD, MessageLayout};

/// The payload lengths a CAN FD frame can have (its DLC codes 0 to 15).
pub const FD_LENGTHS: [usize; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

/// The CAN FD bit-rate-switch flag (`CANFD_BRS`): the data phase is sent at
/// the faster bit rate.
pub const FD_BRS: u8 = 0x01;
/// The CAN FD error-state-indicator flag (`CANFD_ESI`): the sender is
/// error passive.
pub const FD_ESI: u8 = 0x02;
/// The flag Linux 5.14+ sets on every CAN FD frame (`CANFD_FDF`).
pub const FD_FDF: u8 = 0x04;

/// Whether `len` bytes is a CAN FD payload length.
pub const fn is_fd_len(len: usize) -> bool {
    matches!(len, 0..=8 | 12 | 16 | 20 | 24 | 32 | 48 | 64)
}

/// A CAN data frame, classic or FD.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    /// CAN ID.
    pub id: u32,
    /// 29-bit ID.
    pub extended: bool,
    /// A CAN FD frame (up to 64 bytes, the FD lengths only).
    pub fd: bool,
    /// CAN FD flags ([`FD_BRS`], [`FD_ESI`], [`FD_FDF`]; 0 for classic frames).
    pub flags: u8,
    /// Payload length.
    pub len: u8,
    /// Payload (first `len` bytes).
    pub data: [u8; MAX_PAYLOAD],
}

impl CanFrame {
    /// A classic frame with this payload, or `None` if it is longer than 8 bytes.
    pub fn new(id: u32, extended: bool, payload: &[u8]) -> Option<CanFrame> {
        if payload.len() > 8 {
            return None;
        }
        Some(Self::build(id, extended, false, 0, payload))
    }

    /// A CAN FD frame with this payload and flags (bits above the three FD
    /// flags are dropped), or `None` if the length is not an FD length.
    pub fn new_fd(id: u32, extended: bool, payload: &[u8], flags: u8) -> Option<CanFrame> {
        if !is_fd_len(payload.len()) {
            return None;
        }
        Some(Self::build(
            id,
            extended,
            true,
            flags & (FD_BRS | FD_ESI | FD_FDF),
            payload,
        ))
    }

    /// A frame of message `m` with this payload: CAN FD (with the bit-rate
    /// switch when the DBC asks for it) for an FD message, classic otherwise.
    pub fn for_message(m: &MessageLayout, payload: &[u8]) -> Option<CanFrame> {
        if m.fd {
            CanFrame::new_fd(m.id, m.extended, payload, if m.brs { FD_BRS } else { 0 })
        } else {
            CanFrame::new(m.id, m.extended, payload)
        }
    }

    fn build(id: u32, extended: bool, fd: bool, flags: u8, payload: &[u8]) -> CanFrame {
        let mut data = [0u8; MAX_PAYLOAD];
        data[..payload.len()].copy_from_slice(payload);
        CanFrame {
            id,
            extended,
            fd,
            flags,
            len: payload.len() as u8,
            data,
        }
    }

    /// The payload.
    pub fn payload(&self) -> &[u8] {
        &self.data[..usize::from(self.len).min(MAX_PAYLOAD)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_by_kind() {
        assert!(CanFrame::new(1, false, &[0; 8]).is_some());
        assert!(CanFrame::new(1, false, &[0; 9]).is_none());
        for n in 0..=MAX_PAYLOAD + 1 {
            assert_eq!(
                CanFrame::new_fd(1, false, &vec![0; n], FD_BRS).is_some(),
                FD_LENGTHS.contains(&n),
                "{n}"
            );
        }
        let f = CanFrame::new_fd(0x50, false, &[7; 64], 0xFF).unwrap();
        assert_eq!((f.fd, f.flags, f.payload().len()), (true, 7, 64));
    }
}
