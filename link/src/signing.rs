//! MAVLink 2 message signing, sans-IO: keys, [`Signer`], [`Verifier`], and the ground-station
//! policy [`GcsSigning`] that the router applies.
//!
//! The wire format (MAVLink 2 spec, "Message signing"; byte for byte as pymavlink's
//! `sign_packet` and `check_signature`): a signed frame has incompat flag `0x01` (set before
//! the CRC is computed, since the CRC covers the header) and 13 bytes after the CRC: the link
//! id, a 48-bit little-endian timestamp and a 6-byte signature, the first 6 bytes of
//! `SHA-256(secret key[32] ‖ frame from STX through CRC ‖ link id ‖ timestamp[6])`. The
//! timestamp counts 10 µs units ([`TICKS_PER_S`] a second) since 2015-01-01 00:00 UTC.
//!
//! What a [`Verifier`] accepts: a signed frame whose signature is right for its key, whose
//! timestamp is newer than the last one accepted from the same (system, component, link id)
//! stream, is at most [`MAX_AHEAD_TICKS`] (60 s) ahead of our clock, and, for a stream it has
//! not seen yet, at most [`NEW_STREAM_MAX_BEHIND_TICKS`] (60 s) behind it (the spec's rule, so
//! that frames captured before a restart cannot be replayed for long after it). Every
//! rejection is counted by reason in [`VerifyStats`]. The signature is checked before the
//! timestamp, so a forged frame cannot move a stream's timestamp.
//!
//! Time is always an argument: `unix_now`, the wall clock as a [`Duration`] since the Unix
//! epoch. A [`Signer`] never goes backwards: it signs with `max(wall clock, last + 1)`.
//!
//! ```
//! use std::time::Duration;
//! use link::frame::{encode, FrameDecoder};
//! use link::signing::{Signer, SigningKey, Verifier};
//! use mavlink::dialects::common::{MavMessage, SYSTEM_TIME_DATA};
//! use mavlink::MavHeader;
//!
//! let key = SigningKey::from_passphrase("correct horse");
//! let now = Duration::from_secs(1_750_000_000);
//! let header = MavHeader { system_id: 1, component_id: 1, sequence: 0 };
//! let unsigned = encode(header, &MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA::default()));
//! let mut signer = Signer::new(key.clone(), 0, 0);
//! let signed = signer.sign(&unsigned, now).expect("our own frame");
//! let mut decoder = FrameDecoder::new();
//! decoder.push(&signed);
//! let frame = decoder.next_frame().expect("a valid frame");
//! let mut verifier = Verifier::new(key);
//! assert!(verifier.verify(&frame, signer.clock(now)).is_ok());
//! assert!(verifier.verify(&frame, signer.clock(now)).is_err(), "a replay");
//! ```

use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Duration;

use mavlink::Message;
use mavlink::dialects::common::{MavMessage, SETUP_SIGNING_DATA};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::endpoint::Source as FrameSource;
use crate::frame::{CRC_LEN, IFLAG_SIGNED, RawFrame, SIGNATURE_LEN, STX_V2, V2_HEADER_LEN};
use crate::store::{StateDir, StoreError};

/// Length of a signing key, bytes.
pub const KEY_LEN: usize = 32;
/// Signing timestamp units per second (the unit is 10 µs).
pub const TICKS_PER_S: u64 = 100_000;
/// 2015-01-01 00:00:00 UTC, the signing epoch, in seconds since the Unix epoch.
pub const SIGNING_EPOCH_UNIX_S: u64 = 1_420_070_400;
/// The largest timestamp the 48-bit wire field holds (about the year 2104).
pub const MAX_TIMESTAMP: u64 = (1 << 48) - 1;
/// A frame more than this far ahead of our clock is rejected: 60 s, in timestamp units.
pub const MAX_AHEAD_TICKS: u64 = 60 * TICKS_PER_S;
/// A frame of a stream not seen before more than this far behind our clock is rejected: 60 s,
/// in timestamp units.
pub const NEW_STREAM_MAX_BEHIND_TICKS: u64 = 60 * TICKS_PER_S;
/// Most (system, component, link id) streams a [`Verifier`] remembers; beyond that the one with
/// the oldest timestamp is forgotten. Only correctly signed frames create streams.
pub const MAX_STREAMS: usize = 256;
/// How far ahead of the timestamps used [`GcsSigning`] persists its timestamp: 10 s, in
/// timestamp units, so the state file is written about every 10 s while frames are signed.
pub const TIMESTAMP_RESERVE_TICKS: u64 = 10 * TICKS_PER_S;
/// The state file of [`SigningStore`], in the state directory (mode 0600).
pub const STATE_FILE: &str = "signing.json";

/// The wall clock as time since the Unix epoch (0 if the clock is before 1970): the `unix_now`
/// that drivers pass in.
pub fn unix_now() -> Duration {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or(Duration::ZERO)
}

/// The signing timestamp (10 µs units since 2015-01-01 UTC) of a wall-clock time given as the
/// time since the Unix epoch; 0 before 2015, [`MAX_TIMESTAMP`] after about 2104.
pub fn timestamp_at(unix_now: Duration) -> u64 {
    let ticks = u64::try_from(unix_now.as_micros() / 10).unwrap_or(u64::MAX);
    ticks
        .saturating_sub(SIGNING_EPOCH_UNIX_S * TICKS_PER_S)
        .min(MAX_TIMESTAMP)
}

// ---------------------------------------------------------------------------------------------
// Keys
// ---------------------------------------------------------------------------------------------

/// A 32-byte MAVLink 2 signing key. Its `Debug` output shows a fingerprint, never the key.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; KEY_LEN]);

impl fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "SigningKey(fingerprint {})", self.fingerprint())
    }
}

/// Why text is not a signing key.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum KeyFormatError {
    /// Not 64 characters once surrounding whitespace is removed.
    #[error(
        "expected 64 hex characters (a 32-byte key) and nothing else but whitespace around them, found {found} characters"
    )]
    Length {
        /// Characters found (bytes, after trimming whitespace).
        found: usize,
    },
    /// A character that is not a hex digit.
    #[error("character {character:?} at position {position} is not a hex digit")]
    NotHex {
        /// The offending character.
        character: char,
        /// Its index among the 64, from 0.
        position: usize,
    },
    /// All 32 bytes zero: SETUP_SIGNING uses it to switch signing off, so it is not a key.
    #[error("the all-zero key is not a key (SETUP_SIGNING uses it to switch signing off)")]
    Zero,
}

/// Why a key file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    /// The file could not be read.
    #[error("cannot read signing key file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        #[source]
        source: std::io::Error,
    },
    /// The file does not hold a key.
    #[error("signing key file {path}: {source}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong with its content.
        #[source]
        source: KeyFormatError,
    },
}

/// A key read from a file, and a warning if others can read the file.
#[derive(Clone, Debug)]
pub struct KeyFile {
    /// The key.
    pub key: SigningKey,
    /// Set when group or others have any access to the file (its mode is not 0600 or 0400).
    pub warning: Option<String>,
}

impl SigningKey {
    /// The key with these bytes.
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// The key MAVProxy's `signing setup PASSPHRASE` derives: SHA-256 of the passphrase.
    pub fn from_passphrase(passphrase: &str) -> Self {
        Self(Sha256::digest(passphrase.as_bytes()).into())
    }

    /// The key's bytes.
    pub fn as_bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

    /// Parses 64 hex characters (either case), with any whitespace around them.
    pub fn parse_hex(text: &[u8]) -> Result<Self, KeyFormatError> {
        let text = text.trim_ascii();
        if text.len() != 2 * KEY_LEN {
            return Err(KeyFormatError::Length { found: text.len() });
        }
        let mut bytes = [0u8; KEY_LEN];
        hex::decode_to_slice(text, &mut bytes).map_err(|e| match e {
            hex::FromHexError::InvalidHexCharacter { c, index } => KeyFormatError::NotHex {
                character: c,
                position: index,
            },
            hex::FromHexError::OddLength | hex::FromHexError::InvalidStringLength => {
                KeyFormatError::Length { found: text.len() }
            }
        })?;
        if bytes == [0; KEY_LEN] {
            return Err(KeyFormatError::Zero);
        }
        Ok(Self(bytes))
    }

    /// The key as 64 lowercase hex characters (the key file format).
    pub fn to_hex(&self) -> String {
        hex::encode(self.0)
    }

    /// A short, non-secret name for the key: 16 hex characters of a hash of it. Two keys with
    /// the same fingerprint are the same key (for all practical purposes).
    pub fn fingerprint(&self) -> String {
        let mut h = Sha256::new();
        h.update(b"blimp signing key fingerprint\0");
        h.update(self.0);
        hex::encode(&h.finalize()[..8])
    }

    /// Reads a key file: 64 hex characters, whitespace around them allowed (a trailing newline).
    pub fn load(path: &Path) -> Result<KeyFile, KeyError> {
        let text = std::fs::read(path).map_err(|source| KeyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let key = Self::parse_hex(&text).map_err(|source| KeyError::Format {
            path: path.to_path_buf(),
            source,
        })?;
        Ok(KeyFile {
            key,
            warning: permissions_warning(path),
        })
    }
}

/// A warning when group or others have any access to `path` (a secret should be mode 0600).
pub fn permissions_warning(path: &Path) -> Option<String> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(path).ok()?.permissions().mode() & 0o777;
    (mode & 0o077 != 0).then(|| {
        format!(
            "{} holds a signing key but group or others can access it (mode {mode:04o}); chmod 600 it",
            path.display()
        )
    })
}

// ---------------------------------------------------------------------------------------------
// Signing
// ---------------------------------------------------------------------------------------------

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
fn signature(key: &SigningKey, signed: &[u8]) -> [u8; 6] {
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

// ---------------------------------------------------------------------------------------------
// Verifying
// ---------------------------------------------------------------------------------------------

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
    signer: Signer,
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

// ---------------------------------------------------------------------------------------------
// Persistence
// ---------------------------------------------------------------------------------------------

/// What the state directory keeps about signing (`signing.json`, mode 0600).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StoredSigning {
    /// Every timestamp signed after a restart is later than this, 10 µs since 2015 (written
    /// ahead of use, [`TIMESTAMP_RESERVE_TICKS`] at a time).
    pub timestamp: u64,
    /// The key SETUP_SIGNING installed, 64 hex characters; `None`: the `--signing-key` file's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub key: Option<String>,
    /// Fingerprint of the `--signing-key` key that `key` replaced: while the file still holds
    /// that key, `key` wins; once the file holds another key, the file wins.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replaces: Option<String>,
}

/// Errors of the signing state file.
#[derive(Debug, thiserror::Error)]
pub enum SigningStoreError {
    /// The file could not be read.
    #[error("reading signing state {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's reason.
        #[source]
        source: std::io::Error,
    },
    /// The file does not parse. It is left in place: it may hold the only copy of a key.
    #[error(
        "signing state {path} is corrupt ({reason}); fix it or remove it (a key SETUP_SIGNING set is then lost)"
    )]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Writing it failed.
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// The signing state file in a state directory.
#[derive(Clone, Debug)]
pub struct SigningStore {
    dir: StateDir,
}

impl SigningStore {
    /// The signing state of `dir`.
    pub fn new(dir: StateDir) -> Self {
        Self { dir }
    }

    /// The file's path.
    pub fn path(&self) -> PathBuf {
        self.dir.path().join(STATE_FILE)
    }

    /// Reads the state; `None` if there is none yet. A key in it is checked; a file others can
    /// read is logged as a warning.
    pub fn load(&self) -> Result<Option<StoredSigning>, SigningStoreError> {
        let path = self.path();
        let text = match std::fs::read(&path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(source) => return Err(SigningStoreError::Io { path, source }),
        };
        let corrupt = |reason: String| SigningStoreError::Corrupt {
            path: path.clone(),
            reason,
        };
        let state: StoredSigning =
            serde_json::from_slice(&text).map_err(|e| corrupt(e.to_string()))?;
        if let Some(key) = &state.key {
            SigningKey::parse_hex(key.as_bytes()).map_err(|e| corrupt(format!("key: {e}")))?;
        }
        if let Some(warning) = permissions_warning(&path) {
            tracing::warn!("{warning}");
        }
        Ok(Some(state))
    }

    /// Writes the state atomically, mode 0600.
    pub fn save(&self, state: &StoredSigning) -> Result<(), StoreError> {
        let json = serde_json::to_vec_pretty(state).unwrap_or_default();
        self.dir.write_atomic_private(STATE_FILE, &json)
    }
}

// ---------------------------------------------------------------------------------------------
// The ground-station policy
// ---------------------------------------------------------------------------------------------

/// How the ground-station links are signed.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SigningOptions {
    /// The key from `--signing-key` (or `[security] signing_key_file`); `None`: no key unless
    /// SETUP_SIGNING installed one in the state directory.
    pub key: Option<SigningKey>,
    /// With a key, still let unsigned frames in when they come from this machine (127.0.0.0/8,
    /// `::1`). Off by default.
    pub allow_unsigned_loopback: bool,
}

/// Why a frame was let in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Admission {
    /// No key: signing is off and everything is let in.
    Open,
    /// Correctly signed with the current key, with a fresh timestamp.
    Signed,
    /// Unsigned, from loopback, and `allow_unsigned_loopback` is on.
    UnsignedLoopback,
}

/// Why a SETUP_SIGNING was not obeyed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum SetupRefused {
    /// Neither signed with the current key nor from a serial link.
    #[error("SETUP_SIGNING refused: it must be signed with the current key or come over serial")]
    NotAuthenticated,
    /// The all-zero key, which asks to switch signing off.
    #[error(
        "SETUP_SIGNING refused: switching signing off over MAVLink is not supported (stop the bridge and remove the key)"
    )]
    Disable,
}

/// Counters of [`GcsSigning`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SigningStats {
    /// Verification counters (accepted and rejected by reason), over every key used.
    pub verify: VerifyStats,
    /// Unsigned frames let in from loopback (`allow_unsigned_loopback`).
    pub unsigned_loopback: u64,
    /// SETUP_SIGNING messages obeyed.
    pub setup_accepted: u64,
    /// SETUP_SIGNING messages refused.
    pub setup_refused: u64,
    /// Outgoing frames dropped because they could not be signed.
    pub sign_errors: u64,
}

/// The router's signing policy: with a key, every frame sent is signed and every frame received
/// must verify ([`admit`](Self::admit)) before it reaches the vehicle or another endpoint;
/// SETUP_SIGNING changes the key when it is signed with the current key or comes over serial.
/// Sans-IO: what must be written to the state directory is handed out by
/// [`take_persist`](Self::take_persist), and must be written before the frame just signed is
/// sent.
#[derive(Clone, Debug, Default)]
pub struct GcsSigning {
    session: Option<Session>,
    allow_unsigned_loopback: bool,
    link_id: u8,
    /// Fingerprint of the `--signing-key` key, if any.
    file_fingerprint: Option<String>,
    /// The key SETUP_SIGNING installed (now or before a restart) and what it replaced.
    installed: Option<(SigningKey, Option<String>)>,
    /// Whether a state directory keeps the state.
    persist: bool,
    /// The timestamp persisted last: signing beyond it needs a new reservation first.
    reserved: u64,
    pending: Option<StoredSigning>,
    /// The policy's own counters; the verification counters live in the session.
    stats: SigningStats,
}

impl GcsSigning {
    /// The policy for `options`, continuing from the state directory's `stored` state (which
    /// wins over `options.key` only while the key file still holds the key it replaced).
    /// `persist`: a state directory keeps the state. `link_id`: ours, in every signature.
    pub fn new(
        options: &SigningOptions,
        stored: Option<StoredSigning>,
        persist: bool,
        link_id: u8,
    ) -> Self {
        let file_fingerprint = options.key.as_ref().map(SigningKey::fingerprint);
        let floor = stored.as_ref().map_or(0, |s| s.timestamp);
        let stored_key = stored.as_ref().and_then(|s| {
            let key = SigningKey::parse_hex(s.key.as_ref()?.as_bytes()).ok()?;
            Some((key, s.replaces.clone()))
        });
        let installed = match (stored_key, &options.key) {
            (Some((key, replaces)), Some(file)) => {
                if key == *file || replaces.as_deref() == file_fingerprint.as_deref() {
                    Some((key, replaces))
                } else {
                    tracing::warn!(
                        "the --signing-key file holds a new key since SETUP_SIGNING last set one: using the file's key {}",
                        file.fingerprint()
                    );
                    None
                }
            }
            (stored, _) => stored,
        };
        let key = installed
            .as_ref()
            .map(|(k, _)| k.clone())
            .or_else(|| options.key.clone());
        Self {
            session: key.map(|k| Session::new(k, link_id, floor)),
            allow_unsigned_loopback: options.allow_unsigned_loopback,
            link_id,
            file_fingerprint,
            installed,
            persist,
            reserved: floor,
            pending: None,
            stats: SigningStats::default(),
        }
    }

    /// The key in use; `None`: signing is off.
    pub fn key(&self) -> Option<&SigningKey> {
        self.session.as_ref().map(Session::key)
    }

    /// Frames signed, accepted and refused (by reason) since the start.
    pub fn stats(&self) -> SigningStats {
        let mut stats = self.stats;
        if let Some(s) = &self.session {
            let v = s.stats();
            stats.verify.accepted += v.accepted;
            stats.verify.unsigned += v.unsigned;
            stats.verify.bad_signature += v.bad_signature;
            stats.verify.replayed += v.replayed;
            stats.verify.stale += v.stale;
            stats.verify.too_far_ahead += v.too_far_ahead;
        }
        stats
    }

    /// Whether a received frame may go on (to the vehicle, to other endpoints). Rejections are
    /// counted.
    pub fn admit(
        &mut self,
        frame: &RawFrame,
        source: FrameSource,
        unix_now: Duration,
    ) -> Result<Admission, Rejection> {
        let Some(session) = &mut self.session else {
            return Ok(Admission::Open);
        };
        if !frame.is_signed() && self.allow_unsigned_loopback && source.is_loopback() {
            self.stats.unsigned_loopback += 1;
            return Ok(Admission::UnsignedLoopback);
        }
        session.verify(frame, unix_now).map(|_| Admission::Signed)
    }

    /// Signs `frame` (an unsigned MAVLink 2 frame we encoded) if there is a key; returns it
    /// unchanged if not. Call [`take_persist`](Self::take_persist) before sending the result.
    pub fn sign(&mut self, frame: Vec<u8>, unix_now: Duration) -> Result<Vec<u8>, SignError> {
        let Some(session) = &mut self.session else {
            return Ok(frame);
        };
        let next = session.signer().next_timestamp(unix_now);
        let signed = session.sign(&frame, unix_now).inspect_err(|_| {
            self.stats.sign_errors += 1;
        })?;
        if self.persist && next >= self.reserved {
            self.reserve(next);
        }
        Ok(signed)
    }

    /// Obeys or refuses a SETUP_SIGNING addressed to us. `admission` is what
    /// [`admit`](Self::admit) said about its frame; `source` where it came from.
    pub fn setup(
        &mut self,
        setup: &SETUP_SIGNING_DATA,
        admission: Result<Admission, Rejection>,
        source: FrameSource,
    ) -> Result<SigningKey, SetupRefused> {
        let result = self.check_setup(setup, admission, source);
        match &result {
            Ok(_) => self.stats.setup_accepted += 1,
            Err(_) => self.stats.setup_refused += 1,
        }
        result
    }

    fn check_setup(
        &mut self,
        setup: &SETUP_SIGNING_DATA,
        admission: Result<Admission, Rejection>,
        source: FrameSource,
    ) -> Result<SigningKey, SetupRefused> {
        let signed = admission == Ok(Admission::Signed);
        if !signed && source != FrameSource::Serial {
            return Err(SetupRefused::NotAuthenticated);
        }
        if setup.secret_key == [0; KEY_LEN] {
            return Err(SetupRefused::Disable);
        }
        let key = SigningKey::from_bytes(setup.secret_key);
        let session = self
            .session
            .get_or_insert_with(|| Session::new(key.clone(), self.link_id, self.reserved));
        session.set_key(key.clone());
        session.signer.observe(setup.initial_timestamp);
        let last = session.signer.last_timestamp();
        self.installed = Some((key.clone(), self.file_fingerprint.clone()));
        self.reserve(last.max(self.reserved));
        Ok(key)
    }

    fn reserve(&mut self, from: u64) {
        self.reserved = from.saturating_add(TIMESTAMP_RESERVE_TICKS);
        self.pending = self.persist.then(|| StoredSigning {
            timestamp: self.reserved,
            key: self.installed.as_ref().map(|(k, _)| k.to_hex()),
            replaces: self.installed.as_ref().and_then(|(_, r)| r.clone()),
        });
    }

    /// State to write to the state directory, if any changed (a new key, or the timestamp
    /// reservation running out).
    pub fn take_persist(&mut self) -> Option<StoredSigning> {
        self.pending.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{FrameDecoder, encode};
    use mavlink::MavHeader;
    use mavlink::dialects::common::{COMMAND_LONG_DATA, HEARTBEAT_DATA, MavCmd};

    /// Generated once with pymavlink 2.4.50 (`MAVLink.signing`: key SHA-256 of
    /// "blimp test vector", link id 3, timestamp 0x0123456789AB, sysid 255, compid 190):
    /// COMMAND_LONG(1, 1, 400 arm, param1 1) then HEARTBEAT(GCS), both signed.
    const PYMAVLINK_KEY: &str = "db811d412937e86889cabe08a10aa3a3eeab11abfa09f3383813ccb6b9b1dc8c";
    const PYMAVLINK_ARM: &str = "fd20010000ffbe4c00000000803f0000000000000000000000000000000000000000000000009001010149d003ab896745230153e941ad9344";
    const PYMAVLINK_HEARTBEAT: &str =
        "fd09010000ffbe000000000000000608000403dab003ac89674523017e2eb98a4470";
    const PYMAVLINK_TS: u64 = 0x0123_4567_89AB;

    fn key() -> SigningKey {
        SigningKey::parse_hex(PYMAVLINK_KEY.as_bytes()).expect("key")
    }

    fn frame_of(bytes: &[u8]) -> RawFrame {
        let mut d = FrameDecoder::new();
        d.push(bytes);
        d.next_frame().expect("a CRC-valid frame")
    }

    fn unix_at(timestamp: u64) -> Duration {
        Duration::from_micros((timestamp + SIGNING_EPOCH_UNIX_S * TICKS_PER_S) * 10)
    }

    fn gcs_header(seq: u8) -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: seq,
        }
    }

    fn arm_msg() -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            target_system: 1,
            target_component: 1,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            confirmation: 0,
            param1: 1.0,
            param2: 0.0,
            param3: 0.0,
            param4: 0.0,
            param5: 0.0,
            param6: 0.0,
            param7: 0.0,
        })
    }

    fn heartbeat_msg() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: mavlink::dialects::common::MavType::MAV_TYPE_GCS,
            autopilot: mavlink::dialects::common::MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: mavlink::dialects::common::MavModeFlag::empty(),
            system_status: mavlink::dialects::common::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    #[test]
    fn signing_matches_pymavlink_byte_for_byte() {
        let arm = hex::decode(PYMAVLINK_ARM).expect("hex");
        let hb = hex::decode(PYMAVLINK_HEARTBEAT).expect("hex");
        // pymavlink signs the first frame with the timestamp it was given, then adds 1.
        let mut signer = Signer::new(key(), 3, PYMAVLINK_TS - 1);
        let ours = signer
            .sign(&encode(gcs_header(0), &arm_msg()), unix_at(0))
            .expect("sign");
        assert_eq!(hex::encode(&ours), PYMAVLINK_ARM);
        // (pymavlink's `pack` does not advance the sequence number; `send` does.)
        let ours = signer
            .sign(&encode(gcs_header(0), &heartbeat_msg()), unix_at(0))
            .expect("sign");
        assert_eq!(hex::encode(&ours), PYMAVLINK_HEARTBEAT);
        // And pymavlink's frames verify here.
        let mut v = Verifier::new(key());
        let clock = PYMAVLINK_TS;
        assert_eq!(
            v.verify(&frame_of(&arm), clock),
            Ok(Verified {
                link_id: 3,
                timestamp: PYMAVLINK_TS
            })
        );
        assert!(v.verify(&frame_of(&hb), clock).is_ok());
    }

    #[test]
    fn every_rejection_reason_is_counted() {
        let key = key();
        let now = unix_at(10 * 365 * 86_400 * TICKS_PER_S); // ten years after 2015
        let mut signer = Signer::new(key.clone(), 0, 0);
        let mut v = Verifier::new(key.clone());
        let clock = signer.clock(now);
        let unsigned = frame_of(&encode(gcs_header(0), &arm_msg()));
        assert_eq!(v.verify(&unsigned, clock), Err(Rejection::Unsigned));

        let good = frame_of(
            &signer
                .sign(&encode(gcs_header(1), &arm_msg()), now)
                .expect("sign"),
        );
        assert!(v.verify(&good, clock).is_ok());
        assert!(
            matches!(
                v.verify(&good, clock),
                Err(Rejection::Replayed { system: 255, .. })
            ),
            "the same bytes twice"
        );

        let mut other = Signer::new(SigningKey::from_passphrase("other"), 0, 0);
        let wrong_key = frame_of(
            &other
                .sign(&encode(gcs_header(2), &arm_msg()), now)
                .expect("sign"),
        );
        assert_eq!(v.verify(&wrong_key, clock), Err(Rejection::BadSignature));

        // A tampered payload byte (CRC fixed up so that it still frames).
        let mut tampered = good.bytes.clone();
        tampered[10 + 28] ^= 1; // the command number
        let crc_at = 10 + usize::from(tampered[1]);
        let crc = mavlink::calculate_crc(&tampered[1..crc_at], MavMessage::extra_crc(76));
        tampered[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
        assert_eq!(
            v.verify(&frame_of(&tampered), clock),
            Err(Rejection::BadSignature)
        );

        let two_min = 120 * TICKS_PER_S;
        let ahead = frame_of(
            &sign_frame(&key, 0, clock + two_min, &encode(gcs_header(3), &arm_msg()))
                .expect("sign"),
        );
        assert!(matches!(
            v.verify(&ahead, clock),
            Err(Rejection::TooFarAhead { .. })
        ));
        // 59 s ahead is fine.
        let near = frame_of(
            &sign_frame(
                &key,
                0,
                clock + 59 * TICKS_PER_S,
                &encode(gcs_header(4), &arm_msg()),
            )
            .expect("sign"),
        );
        assert!(v.verify(&near, clock).is_ok());

        // A new stream (link id 9) two minutes in the past.
        let stale = frame_of(
            &sign_frame(&key, 9, clock - two_min, &encode(gcs_header(5), &arm_msg()))
                .expect("sign"),
        );
        assert!(matches!(
            v.verify(&stale, clock),
            Err(Rejection::Stale { .. })
        ));

        let s = v.stats();
        assert_eq!(
            (
                s.accepted,
                s.unsigned,
                s.bad_signature,
                s.replayed,
                s.too_far_ahead,
                s.stale
            ),
            (2, 1, 2, 1, 1, 1),
            "{s:?}"
        );
        assert_eq!(s.rejected(), 6);
    }

    #[test]
    fn a_forged_frame_does_not_move_its_stream() {
        let key = key();
        let now = unix_at(10_000 * TICKS_PER_S);
        let mut v = Verifier::new(key.clone());
        let clock = timestamp_at(now);
        let mut forger = Signer::new(
            SigningKey::from_passphrase("guess"),
            0,
            clock + 50 * TICKS_PER_S,
        );
        let forged = frame_of(
            &forger
                .sign(&encode(gcs_header(0), &arm_msg()), now)
                .expect("sign"),
        );
        assert_eq!(v.verify(&forged, clock), Err(Rejection::BadSignature));
        let real = frame_of(
            &sign_frame(&key, 0, clock + 1, &encode(gcs_header(1), &arm_msg())).expect("sign"),
        );
        assert!(v.verify(&real, clock).is_ok());
    }

    #[test]
    fn signer_never_goes_backwards_and_follows_the_wall_clock() {
        let mut s = Signer::new(key(), 0, 1_000);
        let frame = encode(gcs_header(0), &heartbeat_msg());
        // The wall clock is behind the floor: last + 1, then + 1.
        s.sign(&frame, unix_at(10)).expect("sign");
        assert_eq!(s.last_timestamp(), 1_001);
        s.sign(&frame, unix_at(10)).expect("sign");
        assert_eq!(s.last_timestamp(), 1_002);
        // The wall clock ahead: it wins.
        s.sign(&frame, unix_at(5_000)).expect("sign");
        assert_eq!(s.last_timestamp(), 5_000);
        // A verified peer ahead of us moves our clock.
        s.observe(9_000);
        assert_eq!(s.next_timestamp(unix_at(5_000)), 9_001);
        assert_eq!(
            timestamp_at(Duration::from_secs(SIGNING_EPOCH_UNIX_S + 1)),
            TICKS_PER_S
        );
        assert_eq!(timestamp_at(Duration::ZERO), 0);
    }

    #[test]
    fn only_our_own_unsigned_v2_frames_are_signed() {
        let mut s = Signer::new(key(), 0, 0);
        let frame = encode(gcs_header(0), &heartbeat_msg());
        let signed = s.sign(&frame, unix_at(1)).expect("sign");
        assert!(matches!(
            s.sign(&signed, unix_at(1)),
            Err(SignError::Flags { flags: 1 })
        ));
        assert!(matches!(
            s.sign(&[0xFE, 0, 0], unix_at(1)),
            Err(SignError::NotV2 { .. })
        ));
        assert!(matches!(
            s.sign(&frame[..frame.len() - 1], unix_at(1)),
            Err(SignError::Length { .. })
        ));
        assert!(matches!(
            sign_frame(&key(), 0, MAX_TIMESTAMP + 1, &frame),
            Err(SignError::TimestampExhausted)
        ));
    }

    #[test]
    fn key_text_is_64_hex_characters_with_whitespace_around() {
        let k = SigningKey::parse_hex(format!("  {}\n", PYMAVLINK_KEY.to_uppercase()).as_bytes())
            .expect("upper case, whitespace");
        assert_eq!(k, key());
        assert_eq!(k.to_hex(), PYMAVLINK_KEY);
        assert_eq!(
            SigningKey::parse_hex(b"abc"),
            Err(KeyFormatError::Length { found: 3 })
        );
        let mut bad = PYMAVLINK_KEY.to_string();
        bad.replace_range(5..6, "g");
        assert_eq!(
            SigningKey::parse_hex(bad.as_bytes()),
            Err(KeyFormatError::NotHex {
                character: 'g',
                position: 5
            })
        );
        let inner_space = format!("{} {}", &PYMAVLINK_KEY[..32], &PYMAVLINK_KEY[33..]);
        assert!(matches!(
            SigningKey::parse_hex(inner_space.as_bytes()),
            Err(KeyFormatError::NotHex { character: ' ', .. })
        ));
        assert_eq!(
            SigningKey::parse_hex("0".repeat(64).as_bytes()),
            Err(KeyFormatError::Zero)
        );
        assert_eq!(
            SigningKey::from_passphrase("blimp test vector"),
            key(),
            "MAVProxy's derivation"
        );
        assert!(
            !format!("{k:?}").contains(PYMAVLINK_KEY),
            "Debug hides the key"
        );
    }

    #[test]
    fn key_files_name_themselves_in_errors_and_warn_when_others_can_read() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("key");
        std::fs::write(&path, format!("{PYMAVLINK_KEY}\n")).expect("write");
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).expect("chmod");
        let loaded = SigningKey::load(&path).expect("load");
        assert_eq!(loaded.key, key());
        assert_eq!(loaded.warning, None);
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).expect("chmod");
        let warning = SigningKey::load(&path)
            .expect("load")
            .warning
            .expect("a warning");
        assert!(
            warning.contains("0644") && warning.contains("key"),
            "{warning}"
        );

        std::fs::write(&path, "passphrase").expect("write");
        let err = SigningKey::load(&path).expect_err("not hex").to_string();
        assert!(
            err.contains(&path.display().to_string()) && err.contains("64 hex"),
            "{err}"
        );
        let missing = dir.path().join("nope");
        let err = SigningKey::load(&missing).expect_err("missing").to_string();
        assert!(err.contains(&missing.display().to_string()), "{err}");
    }

    fn options(key: Option<SigningKey>) -> SigningOptions {
        SigningOptions {
            key,
            allow_unsigned_loopback: false,
        }
    }

    fn setup_msg(key: &SigningKey, initial_timestamp: u64) -> SETUP_SIGNING_DATA {
        SETUP_SIGNING_DATA {
            initial_timestamp,
            target_system: 1,
            target_component: 1,
            secret_key: *key.as_bytes(),
        }
    }

    #[test]
    fn setup_signing_needs_a_signature_or_serial() {
        let net = FrameSource::Udp("10.0.0.2:14550".parse().expect("addr"));
        let new = SigningKey::from_passphrase("new");
        let mut g = GcsSigning::new(&options(Some(key())), None, true, 0);
        let unsigned = Err(Rejection::Unsigned);
        assert_eq!(
            g.setup(&setup_msg(&new, 0), unsigned, net),
            Err(SetupRefused::NotAuthenticated)
        );
        assert_eq!(
            g.setup(&setup_msg(&new, 0), Ok(Admission::UnsignedLoopback), net),
            Err(SetupRefused::NotAuthenticated)
        );
        assert_eq!(g.key(), Some(&key()));
        assert_eq!(g.take_persist(), None);
        assert_eq!(
            g.setup(
                &setup_msg(&SigningKey([0; 32]), 0),
                Ok(Admission::Signed),
                net
            ),
            Err(SetupRefused::Disable)
        );
        assert_eq!(
            g.setup(&setup_msg(&new, 77), Ok(Admission::Signed), net),
            Ok(new.clone())
        );
        assert_eq!(g.key(), Some(&new));
        let stored = g.take_persist().expect("the new key is persisted");
        assert_eq!(stored.key.as_deref(), Some(new.to_hex().as_str()));
        assert_eq!(stored.replaces, Some(key().fingerprint()));
        assert!(stored.timestamp > 77);
        // Over serial even unsigned (physical access).
        let newer = SigningKey::from_passphrase("newer");
        assert_eq!(
            g.setup(&setup_msg(&newer, 0), unsigned, FrameSource::Serial),
            Ok(newer.clone())
        );
        let s = g.stats();
        assert_eq!((s.setup_accepted, s.setup_refused), (2, 3));
        // Without any key, serial turns signing on.
        let mut off = GcsSigning::new(&options(None), None, false, 0);
        assert_eq!(off.key(), None);
        assert_eq!(
            off.setup(&setup_msg(&new, 0), Ok(Admission::Open), net),
            Err(SetupRefused::NotAuthenticated)
        );
        assert!(
            off.setup(
                &setup_msg(&new, 0),
                Ok(Admission::Open),
                FrameSource::Serial
            )
            .is_ok()
        );
        assert_eq!(off.key(), Some(&new));
        assert_eq!(off.take_persist(), None, "no state directory");
    }

    #[test]
    fn the_newest_key_wins_across_restarts() {
        let file = key();
        let set = SigningKey::from_passphrase("set by SETUP_SIGNING");
        let stored = StoredSigning {
            timestamp: 500,
            key: Some(set.to_hex()),
            replaces: Some(file.fingerprint()),
        };
        // The file still holds the key SETUP_SIGNING replaced: the stored key.
        let g = GcsSigning::new(&options(Some(file.clone())), Some(stored.clone()), true, 0);
        assert_eq!(g.key(), Some(&set));
        // No file: the stored key.
        let g = GcsSigning::new(&options(None), Some(stored.clone()), true, 0);
        assert_eq!(g.key(), Some(&set));
        // The file changed since: the file.
        let edited = SigningKey::from_passphrase("edited");
        let g = GcsSigning::new(
            &options(Some(edited.clone())),
            Some(stored.clone()),
            true,
            0,
        );
        assert_eq!(g.key(), Some(&edited));
        // Only a timestamp stored: the file's key, the timestamp as floor.
        let mut g = GcsSigning::new(
            &options(Some(file.clone())),
            Some(StoredSigning {
                timestamp: 900_000,
                ..Default::default()
            }),
            true,
            0,
        );
        assert_eq!(g.key(), Some(&file));
        g.sign(encode(gcs_header(0), &heartbeat_msg()), unix_at(10))
            .expect("sign");
        let p = g.take_persist().expect("reservation");
        assert_eq!(p.timestamp, 900_001 + TIMESTAMP_RESERVE_TICKS);
        assert_eq!(p.key, None);
    }

    #[test]
    fn the_timestamp_is_persisted_ahead_of_use_about_every_10_s() {
        let mut g = GcsSigning::new(&options(Some(key())), None, true, 0);
        let frame = encode(gcs_header(0), &heartbeat_msg());
        let t0 = 100_000 * TICKS_PER_S;
        let mut writes = Vec::new();
        // 30 s of frames at 100 Hz.
        for i in 0..3000u64 {
            let ts = t0 + i * TICKS_PER_S / 100;
            g.sign(frame.clone(), unix_at(ts)).expect("sign");
            if let Some(p) = g.take_persist() {
                assert!(p.timestamp > ts, "written before use");
                writes.push(p.timestamp);
            }
        }
        assert_eq!(writes.len(), 3, "{writes:?}");
        assert_eq!(writes[0], t0 + TIMESTAMP_RESERVE_TICKS);
        // Without a state directory nothing is asked for.
        let mut g = GcsSigning::new(&options(Some(key())), None, false, 0);
        g.sign(frame, unix_at(t0)).expect("sign");
        assert_eq!(g.take_persist(), None);
    }

    #[test]
    fn unsigned_loopback_is_an_opt_in() {
        let unsigned = frame_of(&encode(gcs_header(0), &arm_msg()));
        let lo = FrameSource::Udp("127.0.0.1:14550".parse().expect("addr"));
        let lo6 = FrameSource::Udp("[::1]:14550".parse().expect("addr"));
        let mapped = FrameSource::Udp("[::ffff:127.0.0.1]:14550".parse().expect("addr"));
        let lan = FrameSource::Udp("192.168.1.5:14550".parse().expect("addr"));
        let now = unix_at(1_000 * TICKS_PER_S);
        let mut closed = GcsSigning::new(&options(Some(key())), None, false, 0);
        assert_eq!(closed.admit(&unsigned, lo, now), Err(Rejection::Unsigned));
        let mut open = GcsSigning::new(
            &SigningOptions {
                key: Some(key()),
                allow_unsigned_loopback: true,
            },
            None,
            false,
            0,
        );
        for src in [lo, lo6, mapped] {
            assert_eq!(
                open.admit(&unsigned, src, now),
                Ok(Admission::UnsignedLoopback),
                "{src:?}"
            );
        }
        assert_eq!(open.admit(&unsigned, lan, now), Err(Rejection::Unsigned));
        assert_eq!(
            open.admit(&unsigned, FrameSource::Serial, now),
            Err(Rejection::Unsigned)
        );
        // A badly signed frame from loopback is still rejected.
        let mut other = Signer::new(SigningKey::from_passphrase("x"), 0, 0);
        let bad = frame_of(
            &other
                .sign(&encode(gcs_header(1), &arm_msg()), now)
                .expect("sign"),
        );
        assert_eq!(open.admit(&bad, lo, now), Err(Rejection::BadSignature));
        let s = open.stats();
        assert_eq!(
            (
                s.unsigned_loopback,
                s.verify.unsigned,
                s.verify.bad_signature
            ),
            (3, 2, 1)
        );
        // No key: everything is let in.
        let mut none = GcsSigning::new(&options(None), None, false, 0);
        assert_eq!(none.admit(&unsigned, lan, now), Ok(Admission::Open));
    }

    #[test]
    fn the_state_file_is_private_and_round_trips() {
        use std::os::unix::fs::PermissionsExt;
        let dir = tempfile::tempdir().expect("tempdir");
        let store = SigningStore::new(StateDir::open(dir.path()).expect("state dir"));
        assert_eq!(store.load().expect("empty"), None);
        let state = StoredSigning {
            timestamp: 42,
            key: Some(key().to_hex()),
            replaces: None,
        };
        store.save(&state).expect("save");
        let mode = std::fs::metadata(store.path())
            .expect("stat")
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(mode, 0o600);
        assert_eq!(store.load().expect("load"), Some(state));
        std::fs::write(store.path(), r#"{"timestamp": 1, "key": "nothex"}"#).expect("write");
        let err = store.load().expect_err("corrupt").to_string();
        assert!(err.contains("signing.json") && err.contains("key"), "{err}");
        assert!(store.path().exists(), "a corrupt file is left in place");
    }
}
