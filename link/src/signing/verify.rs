//! Verifying peers' frames: [`Verifier`] (signature, then per-stream timestamps), its
//! rejection counters, and a [`Session`] that signs and verifies one link.

use std::collections::HashMap;
use std::time::Duration;

use super::*;
use crate::frame::{RawFrame, SIGNATURE_LEN};

/// Why a received frame was not accepted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum Rejection {
    /// No signature (MAVLink 1, or MAVLink 2 without the signed flag).
    #[error("unsigned")]
    Unsigned,
    /// The signature does not match the key (another key, or a forged or altered frame).
    #[error("bad signature")]
    BadSignature,
    /// The timestamp is not newer than the last one accepted from its stream (a replay).
    #[error(
        "timestamp {timestamp} not newer than {last}, the last accepted from {system}/{component} link {link_id} (a replay?)"
    )]
    Replayed {
        /// Sender system id.
        system: u8,
        /// Sender component id.
        component: u8,
        /// The signature's link id.
        link_id: u8,
        /// The frame's timestamp, 10 µs since 2015.
        timestamp: u64,
        /// The stream's last accepted timestamp.
        last: u64,
    },
    /// A stream not seen before starts more than 60 s behind our clock.
    #[error("timestamp {timestamp} of a new stream is more than 60 s behind our clock {clock}")]
    Stale {
        /// The frame's timestamp, 10 µs since 2015.
        timestamp: u64,
        /// Our clock, 10 µs since 2015.
        clock: u64,
    },
    /// More than 60 s ahead of our clock.
    #[error("timestamp {timestamp} is more than 60 s ahead of our clock {clock}")]
    TooFarAhead {
        /// The frame's timestamp, 10 µs since 2015.
        timestamp: u64,
        /// Our clock, 10 µs since 2015.
        clock: u64,
    },
}

/// Counters of one [`Verifier`] (or [`GcsSigning`]), monotonic.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct VerifyStats {
    /// Correctly signed, fresh frames.
    pub accepted: u64,
    /// Rejected: unsigned.
    pub unsigned: u64,
    /// Rejected: bad signature.
    pub bad_signature: u64,
    /// Rejected: timestamp not newer than the stream's last (replays).
    pub replayed: u64,
    /// Rejected: a new stream more than 60 s behind our clock.
    pub stale: u64,
    /// Rejected: more than 60 s ahead of our clock.
    pub too_far_ahead: u64,
}

impl VerifyStats {
    /// Frames rejected for any reason.
    pub fn rejected(&self) -> u64 {
        self.unsigned + self.bad_signature + self.replayed + self.stale + self.too_far_ahead
    }

    fn count(&mut self, result: &Result<Verified, Rejection>) {
        match result {
            Ok(_) => self.accepted += 1,
            Err(Rejection::Unsigned) => self.unsigned += 1,
            Err(Rejection::BadSignature) => self.bad_signature += 1,
            Err(Rejection::Replayed { .. }) => self.replayed += 1,
            Err(Rejection::Stale { .. }) => self.stale += 1,
            Err(Rejection::TooFarAhead { .. }) => self.too_far_ahead += 1,
        }
    }
}

/// What a verified frame's signature said.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Verified {
    /// The sender's link id.
    pub link_id: u8,
    /// The frame's timestamp, 10 µs since 2015.
    pub timestamp: u64,
}

/// Checks signatures and timestamps of received frames; see the [module docs](self).
#[derive(Clone, Debug)]
pub struct Verifier {
    key: SigningKey,
    /// Last accepted timestamp per (system, component, link id).
    streams: HashMap<(u8, u8, u8), u64>,
    stats: VerifyStats,
}

impl Verifier {
    /// A verifier for `key` that has seen no stream yet.
    pub fn new(key: SigningKey) -> Self {
        Self {
            key,
            streams: HashMap::new(),
            stats: VerifyStats::default(),
        }
    }

    /// Verifies with `key` from now on; the streams' timestamps are kept.
    pub fn set_key(&mut self, key: SigningKey) {
        self.key = key;
    }

    /// Counters since creation.
    pub fn stats(&self) -> VerifyStats {
        self.stats
    }

    /// Checks `frame` against the key and the timestamps seen, with our clock at `clock` (10 µs
    /// since 2015, see [`Signer::clock`]); an accepted frame becomes its stream's newest.
    pub fn verify(&mut self, frame: &RawFrame, clock: u64) -> Result<Verified, Rejection> {
        let result = self.check(frame, clock);
        self.stats.count(&result);
        result
    }

    fn check(&mut self, frame: &RawFrame, clock: u64) -> Result<Verified, Rejection> {
        let bytes = &frame.bytes;
        if !frame.is_signed() || bytes.len() < SIGNATURE_LEN {
            return Err(Rejection::Unsigned);
        }
        let (signed, sig) = bytes.split_at(bytes.len() - 6);
        let expected = signature(&self.key, signed);
        // Compare without an early exit, so the time taken does not tell how much matched.
        if expected
            .iter()
            .zip(sig)
            .fold(0u8, |acc, (a, b)| acc | (a ^ b))
            != 0
        {
            return Err(Rejection::BadSignature);
        }
        let at = bytes.len() - SIGNATURE_LEN;
        let link_id = bytes[at];
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&bytes[at + 1..at + 7]);
        let timestamp = u64::from_le_bytes(ts);
        if timestamp > clock.saturating_add(MAX_AHEAD_TICKS) {
            return Err(Rejection::TooFarAhead { timestamp, clock });
        }
        let stream = (frame.system_id, frame.component_id, link_id);
        match self.streams.get(&stream) {
            Some(&last) if timestamp <= last => {
                return Err(Rejection::Replayed {
                    system: stream.0,
                    component: stream.1,
                    link_id,
                    timestamp,
                    last,
                });
            }
            Some(_) => {}
            None => {
                if timestamp.saturating_add(NEW_STREAM_MAX_BEHIND_TICKS) < clock {
                    return Err(Rejection::Stale { timestamp, clock });
                }
                if self.streams.len() >= MAX_STREAMS
                    && let Some(oldest) = self
                        .streams
                        .iter()
                        .min_by_key(|(_, t)| **t)
                        .map(|(k, _)| *k)
                {
                    self.streams.remove(&oldest);
                }
            }
        }
        self.streams.insert(stream, timestamp);
        Ok(Verified { link_id, timestamp })
    }
}

/// A [`Signer`] and a [`Verifier`] sharing one key and one clock: one signed link.
#[derive(Clone, Debug)]
pub struct Session {
    pub(super) signer: Signer,
    verifier: Verifier,
}

impl Session {
    /// Signs with `link_id`, every timestamp later than `after`; verifies with the same key.
    pub fn new(key: SigningKey, link_id: u8, after: u64) -> Self {
        Self {
            verifier: Verifier::new(key.clone()),
            signer: Signer::new(key, link_id, after),
        }
    }

    /// The key.
    pub fn key(&self) -> &SigningKey {
        self.signer.key()
    }

    /// The signer (its clock and last timestamp).
    pub fn signer(&self) -> &Signer {
        &self.signer
    }

    /// Verification counters.
    pub fn stats(&self) -> VerifyStats {
        self.verifier.stats()
    }

    /// Signs and verifies with `key` from now on; timestamps and streams carry on.
    pub fn set_key(&mut self, key: SigningKey) {
        self.verifier.set_key(key.clone());
        self.signer.set_key(key);
    }

    /// Signs an unsigned MAVLink 2 frame at `unix_now`.
    pub fn sign(&mut self, frame: &[u8], unix_now: Duration) -> Result<Vec<u8>, SignError> {
        self.signer.sign(frame, unix_now)
    }

    /// Verifies `frame` against our clock at `unix_now`; an accepted timestamp moves our clock
    /// forward if it is ahead.
    pub fn verify(&mut self, frame: &RawFrame, unix_now: Duration) -> Result<Verified, Rejection> {
        let verified = self.verifier.verify(frame, self.signer.clock(unix_now))?;
        self.signer.observe(verified.timestamp);
        Ok(verified)
    }
}
