//! Incremental, sans-IO MAVLink framing shared by every transport.
//!
//! [`FrameDecoder`] turns an arbitrary byte stream (a serial line, a TCP stream, a sequence of
//! UDP datagrams from one peer, a log file) into [`RawFrame`]s. It does no I/O: callers
//! [`push`](FrameDecoder::push) the bytes they read and drain
//! [`next_frame`](FrameDecoder::next_frame) until it returns `None`.
//!
//! What the decoder accepts:
//! - MAVLink 1 frames (STX `0xFE`, 8 bytes of overhead) and MAVLink 2 frames (STX `0xFD`,
//!   12 bytes of overhead), including signed MAVLink 2 frames (incompat flag `0x01`, 13 more
//!   bytes of signature) and MAVLink 2 frames whose trailing zero payload bytes were truncated.
//! - Only frames whose CRC checks out against the common dialect's `CRC_EXTRA`. A message id the
//!   common dialect does not know cannot be CRC-checked, so it is skipped and counted in
//!   [`DecoderStats::unknown_messages`].
//!
//! What it rejects, and how it recovers: garbage, a bad CRC, an unknown message id or unknown
//! MAVLink 2 incompat flags (for example rust-mavlink's non-standard 32-bit system id flag)
//! drop **one** byte and the search restarts at the next STX, so a valid frame that follows a
//! false start is never lost. The buffer holds at most [`MAX_BUFFERED`] bytes (64 KiB); beyond
//! that the oldest bytes are dropped and counted in [`DecoderStats::bytes_discarded`].
//!
//! Signatures are carried along unchanged; [`crate::signing`] signs and verifies them. [`encode`]
//! always writes unsigned MAVLink 2.
//!
//! ```
//! use link::frame::{encode, FrameDecoder};
//! use mavlink::dialects::common::{MavMessage, SYSTEM_TIME_DATA};
//! use mavlink::MavHeader;
//!
//! let header = MavHeader { system_id: 1, component_id: 1, sequence: 7 };
//! let bytes = encode(header, &MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA::default()));
//! let mut decoder = FrameDecoder::new();
//! decoder.push(b"noise");
//! decoder.push(&bytes);
//! let frame = decoder.next_frame().expect("one frame");
//! assert_eq!((frame.system_id, frame.sequence), (1, 7));
//! assert!(decoder.next_frame().is_none());
//! ```

use mavlink::dialects::common::MavMessage;
use mavlink::error::ParserError;
use mavlink::{MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message};

/// Start-of-frame marker of MAVLink 1.
pub const STX_V1: u8 = 0xFE;
/// Start-of-frame marker of MAVLink 2.
pub const STX_V2: u8 = 0xFD;
/// MAVLink 2 incompat flag: the frame carries a 13-byte signature after the CRC.
pub const IFLAG_SIGNED: u8 = 0x01;
/// Length of a MAVLink 2 signature (link id, 6-byte timestamp, 6-byte signature).
pub const SIGNATURE_LEN: usize = 13;
/// Longest possible wire frame: signed MAVLink 2 with a 255-byte payload (280 bytes).
pub const MAX_FRAME_LEN: usize = V2_HEADER_LEN + 255 + CRC_LEN + SIGNATURE_LEN;
/// Most bytes a [`FrameDecoder`] buffers before it drops the oldest (64 KiB).
pub const MAX_BUFFERED: usize = 64 * 1024;

/// STX + len + seq + sysid + compid + msgid.
const V1_HEADER_LEN: usize = 6;
/// STX + len + incompat + compat + seq + sysid + compid + 3-byte msgid.
pub(crate) const V2_HEADER_LEN: usize = 10;
pub(crate) const CRC_LEN: usize = 2;

/// Why a frame could not be framed or decoded.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// The first byte is not a MAVLink start-of-frame marker.
    #[error("not a MAVLink frame: first byte 0x{byte:02X} is neither 0xFE nor 0xFD")]
    BadStx {
        /// The byte found instead.
        byte: u8,
    },
    /// MAVLink 2 incompat flags this implementation does not understand (only 0x01, signed).
    #[error("unsupported MAVLink 2 incompat flags 0x{flags:02X}")]
    UnsupportedFlags {
        /// The incompat flags byte.
        flags: u8,
    },
    /// The byte count does not match the length the header announces.
    #[error("frame length mismatch: header announces {expected} bytes, got {actual}")]
    Length {
        /// Length announced by the header, in bytes.
        expected: usize,
        /// Bytes actually present.
        actual: usize,
    },
    /// The message id is not part of the common dialect.
    #[error("message id {message_id} is not in the common dialect")]
    UnknownMessage {
        /// The MAVLink message id.
        message_id: u32,
    },
    /// The CRC does not match the header, payload and the dialect's CRC_EXTRA.
    #[error(
        "CRC mismatch for message id {message_id}: frame has 0x{found:04X}, computed 0x{computed:04X}"
    )]
    Crc {
        /// The MAVLink message id.
        message_id: u32,
        /// CRC carried by the frame.
        found: u16,
        /// CRC computed over the frame.
        computed: u16,
    },
    /// The payload does not parse as the message (e.g. an enum value the dialect lacks).
    #[error("cannot parse message id {message_id}")]
    Parse {
        /// The MAVLink message id.
        message_id: u32,
        /// What rust-mavlink reported.
        #[source]
        source: ParserError,
    },
}

/// One complete MAVLink wire frame, CRC-checked if it came out of a [`FrameDecoder`].
///
/// Routable without being decodable: a router forwards `bytes` unchanged, so messages with enum
/// values the dialect lacks (rust-mavlink issue #112) still pass through.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RawFrame {
    /// MAVLink 1 or 2.
    pub version: MavlinkVersion,
    /// Packet sequence number.
    pub sequence: u8,
    /// Sender system id.
    pub system_id: u8,
    /// Sender component id.
    pub component_id: u8,
    /// Message id (24 bits in MAVLink 2, 8 bits in MAVLink 1).
    pub message_id: u32,
    /// The whole wire frame: STX through CRC, plus the signature if signed.
    pub bytes: Vec<u8>,
}

impl RawFrame {
    /// Parses the header of one complete wire frame, without checking the CRC.
    ///
    /// Used for frames whose boundaries are already known (tlog records). `bytes` must hold
    /// exactly one frame.
    pub fn from_bytes(bytes: Vec<u8>) -> Result<Self, FrameError> {
        let Some(expected) = wire_len(&bytes)? else {
            return Err(FrameError::Length {
                expected: V1_HEADER_LEN + CRC_LEN,
                actual: bytes.len(),
            });
        };
        if bytes.len() != expected {
            return Err(FrameError::Length {
                expected,
                actual: bytes.len(),
            });
        }
        Ok(Self::from_exact(bytes))
    }

    /// Builds the frame from bytes whose length [`wire_len`] already validated.
    fn from_exact(bytes: Vec<u8>) -> Self {
        if bytes[0] == STX_V1 {
            Self {
                version: MavlinkVersion::V1,
                sequence: bytes[2],
                system_id: bytes[3],
                component_id: bytes[4],
                message_id: u32::from(bytes[5]),
                bytes,
            }
        } else {
            Self {
                version: MavlinkVersion::V2,
                sequence: bytes[4],
                system_id: bytes[5],
                component_id: bytes[6],
                message_id: u32::from_le_bytes([bytes[7], bytes[8], bytes[9], 0]),
                bytes,
            }
        }
    }

    /// Whether this is a signed MAVLink 2 frame.
    pub fn is_signed(&self) -> bool {
        self.version == MavlinkVersion::V2 && self.bytes[2] & IFLAG_SIGNED != 0
    }

    /// The payload bytes (possibly truncated by MAVLink 2 zero trimming).
    pub fn payload(&self) -> &[u8] {
        let (start, len) = self.payload_span();
        &self.bytes[start..start + len]
    }

    fn payload_span(&self) -> (usize, usize) {
        let len = usize::from(self.bytes[1]);
        match self.version {
            MavlinkVersion::V1 => (V1_HEADER_LEN, len),
            MavlinkVersion::V2 => (V2_HEADER_LEN, len),
        }
    }

    /// Checks the CRC against the common dialect's CRC_EXTRA.
    pub fn check_crc(&self) -> Result<(), FrameError> {
        check_crc(&self.bytes, self.version, self.message_id)
    }

    /// Checks the CRC and parses the message.
    ///
    /// An unknown message id or an enum value the dialect lacks is an error; the raw frame
    /// stays routable.
    pub fn decode(&self) -> Result<(MavHeader, MavMessage), FrameError> {
        self.check_crc()?;
        let message =
            MavMessage::parse(self.version, self.message_id, self.payload()).map_err(|source| {
                match source {
                    ParserError::UnknownMessage { id } => {
                        FrameError::UnknownMessage { message_id: id }
                    }
                    source => FrameError::Parse {
                        message_id: self.message_id,
                        source,
                    },
                }
            })?;
        let header = MavHeader {
            system_id: u32::from(self.system_id),
            component_id: self.component_id,
            sequence: self.sequence,
        };
        Ok((header, message))
    }

    /// `(target system, target component)` of a decodable, addressed message, for routing.
    ///
    /// A message that names only a target system (e.g. `SET_MODE`) gets component 0, which
    /// MAVLink reads as "every component". `None` for broadcast-only messages (`HEARTBEAT`) and
    /// for frames that do not decode.
    pub fn target(&self) -> Option<(u8, u8)> {
        let (_, message) = self.decode().ok()?;
        let system = message.target_system_id()?;
        Some((system, message.target_component_id().unwrap_or(0)))
    }
}

/// Serializes `msg` as MAVLink 2 wire bytes (payload zero-trimmed, unsigned).
///
/// `header.system_id` must be at most 255: rust-mavlink encodes larger ids with its
/// non-standard 32-bit system id flag, which other tools and [`FrameDecoder`] reject.
pub fn encode(header: MavHeader, msg: &MavMessage) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(header, msg);
    raw.raw_bytes().to_vec()
}

/// Total wire length of the frame starting at `prefix[0]`.
///
/// `Ok(None)` while fewer than the 3 bytes needed to tell are present.
pub(crate) fn wire_len(prefix: &[u8]) -> Result<Option<usize>, FrameError> {
    let Some(&stx) = prefix.first() else {
        return Ok(None);
    };
    match stx {
        STX_V1 => Ok(prefix
            .get(1)
            .map(|&len| V1_HEADER_LEN + usize::from(len) + CRC_LEN)),
        STX_V2 => {
            let (Some(&len), Some(&flags)) = (prefix.get(1), prefix.get(2)) else {
                return Ok(None);
            };
            if flags & !IFLAG_SIGNED != 0 {
                return Err(FrameError::UnsupportedFlags { flags });
            }
            let signature = if flags & IFLAG_SIGNED != 0 {
                SIGNATURE_LEN
            } else {
                0
            };
            Ok(Some(V2_HEADER_LEN + usize::from(len) + CRC_LEN + signature))
        }
        byte => Err(FrameError::BadStx { byte }),
    }
}

/// Whether the common dialect knows `message_id` (and so its CRC_EXTRA).
fn is_known(message_id: u32) -> bool {
    // `extra_crc` answers 0 for unknown ids, which is also a legal CRC_EXTRA, so ask for a
    // default message instead.
    MavMessage::default_message_from_id(message_id).is_some()
}

/// CRC check of one complete, length-validated frame.
fn check_crc(bytes: &[u8], version: MavlinkVersion, message_id: u32) -> Result<(), FrameError> {
    if !is_known(message_id) {
        return Err(FrameError::UnknownMessage { message_id });
    }
    let header_len = match version {
        MavlinkVersion::V1 => V1_HEADER_LEN,
        MavlinkVersion::V2 => V2_HEADER_LEN,
    };
    let crc_at = header_len + usize::from(bytes[1]);
    let computed = mavlink::calculate_crc(&bytes[1..crc_at], MavMessage::extra_crc(message_id));
    let found = u16::from_le_bytes([bytes[crc_at], bytes[crc_at + 1]]);
    if computed == found {
        Ok(())
    } else {
        Err(FrameError::Crc {
            message_id,
            found,
            computed,
        })
    }
}

/// Counters of one [`FrameDecoder`], monotonic since it was created.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DecoderStats {
    /// Frames returned by `next_frame`.
    pub frames: u64,
    /// Candidate frames whose CRC did not match.
    pub crc_errors: u64,
    /// Candidate frames with a message id outside the common dialect (cannot be CRC-checked).
    pub unknown_messages: u64,
    /// Bytes thrown away: garbage between frames, false starts, buffer overflow.
    pub bytes_discarded: u64,
}

impl std::ops::AddAssign for DecoderStats {
    fn add_assign(&mut self, other: Self) {
        self.frames += other.frames;
        self.crc_errors += other.crc_errors;
        self.unknown_messages += other.unknown_messages;
        self.bytes_discarded += other.bytes_discarded;
    }
}

/// Incremental MAVLink 1/2 frame decoder; see the [module docs](self).
#[derive(Debug, Default)]
pub struct FrameDecoder {
    /// Buffered bytes; `buf[start..]` is still undecoded.
    buf: Vec<u8>,
    start: usize,
    stats: DecoderStats,
}

impl FrameDecoder {
    /// An empty decoder.
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends bytes read from the transport. Keeps at most [`MAX_BUFFERED`] bytes, dropping the
    /// oldest.
    pub fn push(&mut self, bytes: &[u8]) {
        self.compact();
        if bytes.len() >= MAX_BUFFERED {
            let dropped = self.buf.len() + bytes.len() - MAX_BUFFERED;
            self.buf.clear();
            self.buf
                .extend_from_slice(&bytes[bytes.len() - MAX_BUFFERED..]);
            self.stats.bytes_discarded += dropped as u64;
            return;
        }
        let overflow = (self.buf.len() + bytes.len()).saturating_sub(MAX_BUFFERED);
        if overflow > 0 {
            self.buf.drain(..overflow);
            self.stats.bytes_discarded += overflow as u64;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// The next complete, CRC-valid frame, or `None` until more bytes are pushed.
    pub fn next_frame(&mut self) -> Option<RawFrame> {
        loop {
            let pending = &self.buf[self.start..];
            let Some(at) = pending.iter().position(|&b| b == STX_V1 || b == STX_V2) else {
                self.discard(pending.len());
                return None;
            };
            self.discard(at);
            let pending = &self.buf[self.start..];
            let len = match wire_len(pending) {
                Ok(Some(len)) => len,
                Ok(None) => return None,
                Err(_) => {
                    self.discard(1);
                    continue;
                }
            };
            if pending.len() < len {
                return None;
            }
            let candidate = &pending[..len];
            let (version, message_id) = if candidate[0] == STX_V1 {
                (MavlinkVersion::V1, u32::from(candidate[5]))
            } else {
                let id = u32::from_le_bytes([candidate[7], candidate[8], candidate[9], 0]);
                (MavlinkVersion::V2, id)
            };
            match check_crc(candidate, version, message_id) {
                Ok(()) => {
                    let frame = RawFrame::from_exact(candidate.to_vec());
                    self.start += len;
                    self.stats.frames += 1;
                    return Some(frame);
                }
                Err(FrameError::UnknownMessage { .. }) => self.stats.unknown_messages += 1,
                Err(_) => self.stats.crc_errors += 1,
            }
            self.discard(1);
        }
    }

    /// Counters since creation.
    pub fn stats(&self) -> DecoderStats {
        self.stats
    }

    /// Bytes buffered but not yet returned as frames or discarded.
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.start
    }

    fn discard(&mut self, n: usize) {
        self.start += n;
        self.stats.bytes_discarded += n as u64;
    }

    fn compact(&mut self) {
        if self.start > 0 {
            self.buf.drain(..self.start);
            self.start = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{HEARTBEAT_DATA, SYSTEM_TIME_DATA};

    fn header() -> MavHeader {
        MavHeader {
            system_id: 1,
            component_id: 1,
            sequence: 3,
        }
    }

    #[test]
    fn wire_len_needs_three_bytes_for_v2() {
        assert_eq!(wire_len(&[STX_V2, 9]).ok().flatten(), None);
        assert_eq!(wire_len(&[STX_V2, 9, 0]).ok().flatten(), Some(21));
        assert_eq!(wire_len(&[STX_V2, 9, 1]).ok().flatten(), Some(34));
        assert_eq!(wire_len(&[STX_V1, 9]).ok().flatten(), Some(17));
        assert!(matches!(
            wire_len(&[STX_V2, 9, 2]),
            Err(FrameError::UnsupportedFlags { flags: 2 })
        ));
        assert!(matches!(
            wire_len(&[0x55]),
            Err(FrameError::BadStx { byte: 0x55 })
        ));
    }

    #[test]
    fn overflow_keeps_newest_bytes() {
        let mut decoder = FrameDecoder::new();
        decoder.push(&vec![0u8; MAX_BUFFERED - 10]);
        let frame = encode(
            header(),
            &MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA::default()),
        );
        decoder.push(&frame);
        assert_eq!(decoder.buffered(), MAX_BUFFERED);
        assert!(decoder.next_frame().is_some());
        assert_eq!(decoder.stats().bytes_discarded, (MAX_BUFFERED - 10) as u64);
    }

    #[test]
    fn huge_push_is_capped() {
        let mut decoder = FrameDecoder::new();
        let mut bytes = vec![0u8; 3 * MAX_BUFFERED];
        let frame = encode(header(), &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()));
        let at = bytes.len() - frame.len();
        bytes[at..].copy_from_slice(&frame);
        decoder.push(&bytes);
        assert!(decoder.buffered() <= MAX_BUFFERED);
        assert_eq!(decoder.next_frame().map(|f| f.bytes), Some(frame));
        assert_eq!(decoder.buffered(), 0);
    }

    #[test]
    fn from_bytes_rejects_wrong_length() {
        let mut frame = encode(
            header(),
            &MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA::default()),
        );
        frame.push(0);
        assert!(matches!(
            RawFrame::from_bytes(frame),
            Err(FrameError::Length { .. })
        ));
    }
}
