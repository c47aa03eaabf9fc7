//! The ground-station policy the router applies: which frames are admitted, SETUP_SIGNING,
//! and what is signed going out ([`GcsSigning`]).

use std::time::Duration;

use mavlink::dialects::common::SETUP_SIGNING_DATA;

use super::*;
use crate::endpoint::Source as FrameSource;
use crate::frame::RawFrame;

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
