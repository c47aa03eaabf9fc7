//! Signing our frames: the signature, [`sign_frame`] and the never-backwards [`Signer`].

use std::time::Duration;

use mavlink::Message;
use mavlink::dialects::common::MavMessage;
use sha2::{Digest, Sha256};

use super::*;
use crate::frame::{CRC_LEN, IFLAG_SIGNED, SIGNATURE_LEN, STX_V2, V2_HEADER_LEN};

/// Why a frame could not be signed (only frames we encoded ourselves are signed, so each of
/// these is a bug in the caller).
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SignError {
    /// Not a MAVLink 2 frame.
    #[error("cannot sign: not a MAVLink 2 frame (first byte {first:?})")]
    NotV2 {
        /// The first byte, if any.
        first: Option<u8>,
    },
    /// The frame's length does not match its header.
    #[error("cannot sign: the frame is {actual} bytes, its header announces {expected}")]
    Length {
        /// Length of an unsigned frame with this header, bytes.
        expected: usize,
        /// Bytes given.
        actual: usize,
    },
    /// Incompat flags are already set (signed already, or unknown flags).
    #[error("cannot sign: incompat flags are 0x{flags:02X} (already signed?)")]
    Flags {
        /// The incompat flags byte.
        flags: u8,
    },
    /// The message id is not in the common dialect, so its CRC cannot be recomputed.
    #[error("cannot sign: message id {message_id} is not in the common dialect")]
    UnknownMessage {
        /// The message id.
        message_id: u32,
    },
    /// The 48-bit timestamp has run out (the year 2104, or a peer pushed our clock there).
    #[error("cannot sign: the signing timestamp has reached its 48-bit limit")]
    TimestampExhausted,
}

/// The 6-byte signature of `signed`: the frame from STX through CRC, the link id and the
/// 6-byte timestamp.
pub(super) fn signature(key: &SigningKey, signed: &[u8]) -> [u8; 6] {
    let mut h = Sha256::new();
    h.update(key.0);
    h.update(signed);
    let digest = h.finalize();
    let mut sig = [0u8; 6];
    sig.copy_from_slice(&digest[..6]);
    sig
}

/// Signs an unsigned MAVLink 2 wire frame (as [`crate::frame::encode`] writes it): sets the
/// signed incompat flag, recomputes the CRC and appends link id, timestamp and signature.
pub fn sign_frame(
    key: &SigningKey,
    link_id: u8,
    timestamp: u64,
    frame: &[u8],
) -> Result<Vec<u8>, SignError> {
    if frame.first() != Some(&STX_V2) || frame.len() < V2_HEADER_LEN {
        return Err(SignError::NotV2 {
            first: frame.first().copied(),
        });
    }
    if timestamp > MAX_TIMESTAMP {
        return Err(SignError::TimestampExhausted);
    }
    let crc_at = V2_HEADER_LEN + usize::from(frame[1]);
    if frame[2] != 0 {
        return Err(SignError::Flags { flags: frame[2] });
    }
    if frame.len() != crc_at + CRC_LEN {
        return Err(SignError::Length {
            expected: crc_at + CRC_LEN,
            actual: frame.len(),
        });
    }
    let message_id = u32::from_le_bytes([frame[7], frame[8], frame[9], 0]);
    if MavMessage::default_message_from_id(message_id).is_none() {
        return Err(SignError::UnknownMessage { message_id });
    }
    let mut out = Vec::with_capacity(frame.len() + SIGNATURE_LEN);
    out.extend_from_slice(frame);
    out[2] |= IFLAG_SIGNED;
    let crc = mavlink::calculate_crc(&out[1..crc_at], MavMessage::extra_crc(message_id));
    out[crc_at..crc_at + CRC_LEN].copy_from_slice(&crc.to_le_bytes());
    out.push(link_id);
    out.extend_from_slice(&timestamp.to_le_bytes()[..6]);
    let sig = signature(key, &out);
    out.extend_from_slice(&sig);
    Ok(out)
}

/// Signs outgoing frames with one key and link id, with a timestamp that never goes backwards.
#[derive(Clone, Debug)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    last: u64,
}

impl Signer {
    /// A signer whose every timestamp will be later than `after` (a timestamp restored from the
    /// state directory; 0 for none).
    pub fn new(key: SigningKey, link_id: u8, after: u64) -> Self {
        Self {
            key,
            link_id,
            last: after,
        }
    }

    /// The key.
    pub fn key(&self) -> &SigningKey {
        &self.key
    }

    /// Signs with `key` from now on; the timestamp carries on.
    pub fn set_key(&mut self, key: SigningKey) {
        self.key = key;
    }

    /// The link id written into every signature.
    pub fn link_id(&self) -> u8 {
        self.link_id
    }

    /// The last timestamp signed with (or the floor it started from).
    pub fn last_timestamp(&self) -> u64 {
        self.last
    }

    /// Our clock: the wall clock, or the last timestamp used if that is later.
    pub fn clock(&self, unix_now: Duration) -> u64 {
        timestamp_at(unix_now).max(self.last)
    }

    /// The timestamp the next [`sign`](Self::sign) at `unix_now` will use.
    pub fn next_timestamp(&self, unix_now: Duration) -> u64 {
        timestamp_at(unix_now).max(self.last.saturating_add(1))
    }

    /// Moves the clock forward to `timestamp` if it is later (a verified peer's timestamp, as
    /// the spec asks, or SETUP_SIGNING's initial timestamp).
    pub fn observe(&mut self, timestamp: u64) {
        self.last = self.last.max(timestamp.min(MAX_TIMESTAMP));
    }

    /// Signs an unsigned MAVLink 2 frame at `unix_now` (see [`sign_frame`]).
    pub fn sign(&mut self, frame: &[u8], unix_now: Duration) -> Result<Vec<u8>, SignError> {
        let timestamp = self.next_timestamp(unix_now);
        let signed = sign_frame(&self.key, self.link_id, timestamp, frame)?;
        self.last = timestamp;
        Ok(signed)
    }
}
