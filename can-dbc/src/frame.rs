//! A classic CAN frame by value: the unit the RX and TX paths pass around.
//!
//! Owns [`CanFrame`] (no allocation, `Copy`). Never panics: a payload longer
//! than 8 bytes is refused by [`CanFrame::new`].

use crate::layout::MAX_DLC;

/// A classic CAN data frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CanFrame {
    /// CAN ID.
    pub id: u32,
    /// 29-bit ID.
    pub extended: bool,
    /// Payload length.
    pub len: u8,
    /// Payload (first `len` bytes).
    pub data: [u8; MAX_DLC],
}

impl CanFrame {
    /// A frame with this payload, or `None` if it is longer than 8 bytes.
    pub fn new(id: u32, extended: bool, payload: &[u8]) -> Option<CanFrame> {
        if payload.len() > MAX_DLC {
            return None;
        }
        let mut data = [0u8; MAX_DLC];
        data[..payload.len()].copy_from_slice(payload);
        Some(CanFrame {
            id,
            extended,
            len: payload.len() as u8,
            data,
        })
    }

    /// The payload.
    pub fn payload(&self) -> &[u8] {
        &self.data[..usize::from(self.len)]
    }
}
