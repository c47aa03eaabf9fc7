//! Input decoding shared by the protocol targets: bytes -> a script of timed MAVLink messages,
//! each carried as real wire bytes through `link::frame::FrameDecoder`.

#![allow(dead_code)] // shared by several fuzz targets, each of which uses a part

use std::time::Duration;

use link::frame::{FrameDecoder, encode};
use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message};

/// Reads the fuzz input front to back; every read past the end gives zeros.
pub struct Bytes<'a> {
    data: &'a [u8],
}

impl<'a> Bytes<'a> {
    pub fn new(data: &'a [u8]) -> Self {
        Self { data }
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    pub fn u8(&mut self) -> u8 {
        match self.data.split_first() {
            Some((b, rest)) => {
                self.data = rest;
                *b
            }
            None => 0,
        }
    }

    pub fn u16(&mut self) -> u16 {
        u16::from_le_bytes([self.u8(), self.u8()])
    }

    pub fn take(&mut self, n: usize) -> &'a [u8] {
        let n = n.min(self.data.len());
        let (head, rest) = self.data.split_at(n);
        self.data = rest;
        head
    }
}

/// Message ids a ground station sends to a vehicle (what the vehicle and mission server
/// handle); the fuzzer picks one by index, or any id with the escape value.
pub const GCS_MESSAGE_IDS: &[u32] = &[
    0,   // HEARTBEAT
    11,  // SET_MODE
    20,  // PARAM_REQUEST_READ
    21,  // PARAM_REQUEST_LIST
    23,  // PARAM_SET
    37,  // MISSION_REQUEST_PARTIAL_LIST
    38,  // MISSION_WRITE_PARTIAL_LIST
    39,  // MISSION_ITEM
    40,  // MISSION_REQUEST
    41,  // MISSION_SET_CURRENT
    43,  // MISSION_REQUEST_LIST
    44,  // MISSION_COUNT
    45,  // MISSION_CLEAR_ALL
    47,  // MISSION_ACK
    51,  // MISSION_REQUEST_INT
    66,  // REQUEST_DATA_STREAM
    69,  // MANUAL_CONTROL
    70,  // RC_CHANNELS_OVERRIDE
    73,  // MISSION_ITEM_INT
    75,  // COMMAND_INT
    76,  // COMMAND_LONG
    82,  // SET_ATTITUDE_TARGET
    84,  // SET_POSITION_TARGET_LOCAL_NED
    86,  // SET_POSITION_TARGET_GLOBAL_INT
    256, // SETUP_SIGNING
];

/// Mission protocol message ids only.
pub const MISSION_MESSAGE_IDS: &[u32] = &[37, 38, 39, 40, 41, 43, 44, 45, 47, 51, 73];

/// One message from the script: sender, and the message as it came out of the decoder.
pub struct Incoming {
    pub header: MavHeader,
    pub message: MavMessage,
}

/// Builds one message from the input: sender (sys, comp), id (from `ids` or any), payload.
/// The message is parsed from the payload, encoded to wire bytes, pushed through a
/// `FrameDecoder` and decoded again, as the bridge receives it. `None` when the payload does
/// not parse as that message.
pub fn message(b: &mut Bytes<'_>, ids: &[u32], decoder: &mut FrameDecoder) -> Option<Incoming> {
    let sys = b.u8();
    let comp = b.u8();
    let pick = usize::from(b.u8());
    let id = match ids.get(pick % (ids.len() + 1)) {
        Some(id) => *id,
        None => u32::from(b.u16()),
    };
    let len = usize::from(b.u8());
    let payload = b.take(len);
    let parsed = MavMessage::parse(MavlinkVersion::V2, id, payload).ok()?;
    let header = MavHeader {
        system_id: u32::from(sys),
        component_id: comp,
        sequence: 0,
    };
    let wire = encode(header, &parsed);
    decoder.push(&wire);
    let frame = decoder.next_frame()?;
    let (header, message) = frame.decode().ok()?;
    assert_eq!(message.message_id(), id, "decoded a different message id");
    Some(Incoming { header, message })
}

/// A time step of 0 to 2550 ms (10 ms units), so timeouts of a few seconds are reachable.
pub fn time_step(b: &mut Bytes<'_>) -> Duration {
    Duration::from_millis(u64::from(b.u8()) * 10)
}
