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

use std::time::Duration;

mod gcs;
mod key;
mod sign;
mod store;
mod verify;

pub use gcs::*;
pub use key::*;
pub use sign::*;
pub use store::*;
pub use verify::*;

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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::endpoint::Source as FrameSource;
    use crate::frame::RawFrame;
    use crate::frame::{FrameDecoder, encode};
    use crate::store::StateDir;
    use mavlink::MavHeader;
    use mavlink::Message;
    use mavlink::dialects::common::{COMMAND_LONG_DATA, HEARTBEAT_DATA, MavCmd};
    use mavlink::dialects::common::{MavMessage, SETUP_SIGNING_DATA};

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
