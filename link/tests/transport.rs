//! Transport layer tests: MAVLink framing, endpoints over loopback and a pseudo-terminal, tlog.
//!
//! Network tests bind port 0 on 127.0.0.1 and every wait has a deadline ([`TIMEOUT`]); property
//! tests run with a fixed seed.

use std::fs::File;
use std::io::{ErrorKind, Read, Write};
use std::os::fd::AsRawFd;
use std::time::{Duration, Instant};

use link::endpoint::{Endpoint, EndpointSpec, SpecError};
use link::frame::{FrameDecoder, FrameError, RawFrame, encode};
use link::tlog::{TlogError, TlogReader, TlogWriter};
use mavlink::dialects::common::{
    ATTITUDE_DATA, COMMAND_LONG_DATA, DISTANCE_SENSOR_DATA, HEARTBEAT_DATA, MISSION_ITEM_INT_DATA,
    MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavSensorOrientation, MavState, MavType,
    SET_ACTUATOR_CONTROL_TARGET_DATA,
};
use mavlink::{MavHeader, MavlinkVersion, Message};
use proptest::prelude::*;
use proptest::test_runner::{Config as ProptestConfig, RngSeed};

/// Longest any test waits for something to arrive.
const TIMEOUT: Duration = Duration::from_secs(5);

fn header(sequence: u8) -> MavHeader {
    MavHeader {
        system_id: 1,
        component_id: 1,
        sequence,
    }
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 4 << 16,
        mavtype: MavType::MAV_TYPE_AIRSHIP,
        autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
        base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn attitude() -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: 123_456,
        roll: 0.01,
        pitch: -0.02,
        yaw: 1.5,
        rollspeed: 0.1,
        pitchspeed: 0.2,
        yawspeed: -0.3,
    })
}

fn command_long() -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        target_system: 1,
        target_component: 1,
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        param1: 1.0,
        ..COMMAND_LONG_DATA::DEFAULT
    })
}

fn actuators() -> MavMessage {
    MavMessage::SET_ACTUATOR_CONTROL_TARGET(SET_ACTUATOR_CONTROL_TARGET_DATA {
        time_usec: 42,
        controls: [0.5, -0.5, 0.25, 0.25, 0.0, 0.0, 0.0, 0.0],
        target_system: 2,
        target_component: 1,
        ..SET_ACTUATOR_CONTROL_TARGET_DATA::DEFAULT
    })
}

fn distance() -> MavMessage {
    MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
        time_boot_ms: 1000,
        min_distance: 4,
        max_distance: 400,
        current_distance: 180,
        orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
        ..DISTANCE_SENSOR_DATA::DEFAULT
    })
}

fn mission_item() -> MavMessage {
    MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
        target_system: 1,
        target_component: 1,
        seq: 3,
        command: MavCmd::MAV_CMD_NAV_WAYPOINT,
        x: 473_977_420,
        y: 85_455_940,
        z: 1.8,
        autocontinue: 1,
        ..MISSION_ITEM_INT_DATA::DEFAULT
    })
}

fn messages() -> Vec<MavMessage> {
    vec![
        heartbeat(),
        attitude(),
        command_long(),
        actuators(),
        distance(),
        mission_item(),
    ]
}

fn payload_of(msg: &MavMessage, version: MavlinkVersion) -> Vec<u8> {
    let mut buf = [0u8; 255];
    let n = msg.ser(version, &mut buf);
    buf[..n].to_vec()
}

/// A MAVLink 1 frame built byte by byte, as a C implementation would.
fn v1_frame(sequence: u8, msg: &MavMessage) -> Vec<u8> {
    let payload = payload_of(msg, MavlinkVersion::V1);
    let id = u8::try_from(msg.message_id()).expect("v1 message id fits a byte");
    let mut frame = vec![0xFE, payload.len() as u8, sequence, 1, 1, id];
    frame.extend_from_slice(&payload);
    let crc = mavlink::calculate_crc(&frame[1..], MavMessage::extra_crc(msg.message_id()));
    frame.extend_from_slice(&crc.to_le_bytes());
    frame
}

/// A MAVLink 2 frame built byte by byte; `flags & 0x01` appends a 13-byte signature.
fn v2_frame(sequence: u8, message_id: u32, payload: &[u8], flags: u8) -> Vec<u8> {
    let id = message_id.to_le_bytes();
    let mut frame = vec![
        0xFD,
        payload.len() as u8,
        flags,
        0,
        sequence,
        1,
        1,
        id[0],
        id[1],
        id[2],
    ];
    frame.extend_from_slice(payload);
    let crc = mavlink::calculate_crc(&frame[1..], MavMessage::extra_crc(message_id));
    frame.extend_from_slice(&crc.to_le_bytes());
    if flags & 0x01 != 0 {
        frame.push(7); // link id
        frame.extend_from_slice(&[1, 2, 3, 4, 5, 6]); // timestamp, 10 us units
        frame.extend_from_slice(&[0xAA; 6]); // signature (not verified)
    }
    frame
}

fn decode_all(bytes: &[u8]) -> (Vec<RawFrame>, FrameDecoder) {
    let mut decoder = FrameDecoder::new();
    decoder.push(bytes);
    let frames = std::iter::from_fn(|| decoder.next_frame()).collect();
    (frames, decoder)
}

fn decoded(frame: &RawFrame) -> MavMessage {
    frame.decode().expect("frame decodes").1
}

/// Polls `endpoints` until `done` holds or [`TIMEOUT`] passes; returns what each received.
fn poll_until(
    endpoints: &mut [&mut Endpoint],
    mut done: impl FnMut(&[Vec<RawFrame>], &[&mut Endpoint]) -> bool,
) -> Vec<Vec<RawFrame>> {
    let deadline = Instant::now() + TIMEOUT;
    let mut received = vec![Vec::new(); endpoints.len()];
    loop {
        for (endpoint, out) in endpoints.iter_mut().zip(received.iter_mut()) {
            endpoint.poll_recv(out).expect("poll_recv");
        }
        if done(&received, endpoints) {
            return received;
        }
        assert!(
            Instant::now() < deadline,
            "timed out; received so far: {:?}",
            received.iter().map(Vec::len).collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn spec(text: &str) -> EndpointSpec {
    text.parse().expect("valid spec")
}

/// The frame decoder and encoder (`link::frame`) on bytes as C implementations write them.
mod framing {
    use super::*;

    #[test]
    fn encode_decode_round_trip_for_several_messages() {
        for (seq, msg) in messages().into_iter().enumerate() {
            let seq = seq as u8;
            let bytes = encode(header(seq), &msg);
            let (frames, decoder) = decode_all(&bytes);
            assert_eq!(frames.len(), 1, "{}", msg.message_name());
            let frame = &frames[0];
            assert_eq!(frame.version, MavlinkVersion::V2);
            assert_eq!(
                (frame.sequence, frame.system_id, frame.component_id),
                (seq, 1, 1)
            );
            assert_eq!(frame.message_id, msg.message_id());
            assert_eq!(frame.bytes, bytes);
            let (hdr, back) = frame.decode().expect("decodes");
            assert_eq!(hdr, header(seq));
            assert_eq!(back, msg);
            assert_eq!(decoder.stats().frames, 1);
            assert_eq!(decoder.stats().bytes_discarded, 0);
        }
    }

    #[test]
    fn target_comes_from_the_decoded_message() {
        let target = |msg: &MavMessage| decode_all(&encode(header(0), msg)).0[0].target();
        assert_eq!(target(&command_long()), Some((1, 1)));
        assert_eq!(target(&actuators()), Some((2, 1)));
        assert_eq!(target(&heartbeat()), None);
        // SET_MODE is deprecated but pymavlink's `set_mode` still sends it; it names only a system.
        #[allow(deprecated)]
        let set_mode = {
            use mavlink::dialects::common::SET_MODE_DATA;
            MavMessage::SET_MODE(SET_MODE_DATA {
                target_system: 9,
                ..SET_MODE_DATA::DEFAULT
            })
        };
        assert_eq!(
            target(&set_mode),
            Some((9, 0)),
            "no target component: all components"
        );
    }

    #[test]
    fn v1_frames_built_by_hand_decode() {
        for msg in [heartbeat(), attitude()] {
            let bytes = v1_frame(17, &msg);
            let (frames, _) = decode_all(&bytes);
            assert_eq!(frames.len(), 1);
            assert_eq!(frames[0].version, MavlinkVersion::V1);
            assert_eq!(frames[0].sequence, 17);
            assert_eq!(frames[0].bytes.len(), 8 + bytes[1] as usize);
            let (hdr, back) = frames[0].decode().expect("v1 decodes");
            assert_eq!(hdr.sequence, 17);
            assert_eq!(back, msg);
        }
    }

    #[test]
    fn truncated_v2_payload_decodes_with_zeros() {
        // ATTITUDE with only time_boot_ms set: MAVLink 2 trims the 24 trailing zero bytes.
        let msg = MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 99,
            ..ATTITUDE_DATA::DEFAULT
        });
        let bytes = v2_frame(0, msg.message_id(), &99u32.to_le_bytes(), 0);
        let (frames, _) = decode_all(&bytes);
        assert_eq!(frames.len(), 1);
        assert_eq!(frames[0].payload().len(), 4);
        assert_eq!(decoded(&frames[0]), msg);
        // Our own encoder trims too.
        assert!(encode(header(0), &msg).len() < 12 + 28);
    }

    #[test]
    fn byte_at_a_time_feeding_recovers_every_frame() {
        let stream: Vec<u8> = messages()
            .iter()
            .enumerate()
            .flat_map(|(i, m)| encode(header(i as u8), m))
            .chain(v1_frame(99, &heartbeat()))
            .collect();
        let mut decoder = FrameDecoder::new();
        let mut frames = Vec::new();
        for byte in &stream {
            decoder.push(std::slice::from_ref(byte));
            while let Some(frame) = decoder.next_frame() {
                frames.push(frame);
            }
        }
        let got: Vec<MavMessage> = frames.iter().map(decoded).collect();
        let mut want = messages();
        want.push(heartbeat());
        assert_eq!(got, want);
        assert_eq!(decoder.stats().bytes_discarded, 0);
        assert_eq!(decoder.buffered(), 0);
    }

    #[test]
    fn garbage_between_frames_is_discarded() {
        // Garbage with false starts: a v2 STX announcing a length that runs into the next frame, a
        // v1 STX, and a v2 STX with unknown incompat flags.
        let garbage: [&[u8]; 4] = [
            b"hello",
            &[0xFD, 0x05, 0x00, 0x11, 0x22],
            &[0x00, 0xFE, 0x01, 0x02],
            &[0xFD, 0x09, 0x80, 0xFD],
        ];
        let mut stream = Vec::new();
        let mut garbage_len = 0;
        for (i, noise) in garbage.iter().enumerate() {
            stream.extend_from_slice(noise);
            garbage_len += noise.len();
            stream.extend(encode(header(i as u8), &attitude()));
        }
        let (frames, decoder) = decode_all(&stream);
        assert_eq!(frames.len(), 4);
        assert!(frames.iter().all(|f| decoded(f) == attitude()));
        assert_eq!(decoder.stats().bytes_discarded, garbage_len as u64);
        assert_eq!(decoder.stats().frames, 4);
    }

    #[test]
    fn corrupted_crc_is_skipped_and_counted() {
        let good_a = encode(header(1), &heartbeat());
        let mut bad = encode(header(2), &attitude());
        bad[12] ^= 0x01; // a payload byte
        let good_b = encode(header(3), &heartbeat());
        assert!(
            !bad[1..].iter().any(|b| *b == 0xFD || *b == 0xFE),
            "no false STX inside"
        );
        let stream = [good_a.clone(), bad.clone(), good_b.clone()].concat();
        let (frames, decoder) = decode_all(&stream);
        let bytes: Vec<_> = frames.iter().map(|f| f.bytes.clone()).collect();
        assert_eq!(bytes, vec![good_a, good_b]);
        assert_eq!(decoder.stats().crc_errors, 1);
        assert_eq!(decoder.stats().bytes_discarded, bad.len() as u64);
        // A raw frame with a bad CRC, e.g. from a tlog, does not decode either.
        let raw = RawFrame::from_bytes(bad).expect("well-formed");
        assert!(matches!(
            raw.decode(),
            Err(FrameError::Crc { message_id: 30, .. })
        ));
    }

    #[test]
    fn unknown_message_id_is_skipped_and_counted() {
        let unknown = v2_frame(0, 0x0A_BCDE, &[1, 2, 3], 0);
        let stream = [unknown.clone(), encode(header(1), &heartbeat())].concat();
        let (frames, decoder) = decode_all(&stream);
        assert_eq!(frames.len(), 1);
        assert_eq!(decoder.stats().unknown_messages, 1);
        let raw = RawFrame::from_bytes(unknown).expect("well-formed");
        assert_eq!(raw.message_id, 0x0A_BCDE);
        assert!(matches!(
            raw.decode(),
            Err(FrameError::UnknownMessage {
                message_id: 0x0A_BCDE
            })
        ));
        assert_eq!(raw.target(), None);
    }

    #[test]
    fn bad_enum_value_stays_routable() {
        // HEARTBEAT with MAV_TYPE 200: the CRC is fine, the dialect has no such enum value.
        let mut payload = payload_of(&heartbeat(), MavlinkVersion::V2);
        payload[4] = 200;
        let bytes = v2_frame(5, 0, &payload, 0);
        let (frames, decoder) = decode_all(&bytes);
        assert_eq!(frames.len(), 1, "valid CRC: the frame is routed");
        assert_eq!(frames[0].bytes, bytes);
        assert_eq!(decoder.stats().crc_errors, 0);
        let err = frames[0].decode().expect_err("invalid enum");
        assert!(
            matches!(err, FrameError::Parse { message_id: 0, .. }),
            "{err}"
        );
        assert!(std::error::Error::source(&err).is_some(), "source kept");
    }

    #[test]
    fn signed_frame_has_thirteen_extra_bytes() {
        let payload = payload_of(&attitude(), MavlinkVersion::V2);
        let signed = v2_frame(8, 30, &payload, 0x01);
        assert_eq!(signed.len(), 12 + payload.len() + 13);
        let stream = [signed.clone(), encode(header(9), &heartbeat())].concat();
        let (frames, decoder) = decode_all(&stream);
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0].bytes, signed);
        assert!(frames[0].is_signed());
        assert!(!frames[1].is_signed());
        assert_eq!(decoded(&frames[0]), attitude());
        assert_eq!(decoder.stats().bytes_discarded, 0);
    }

    #[test]
    fn unsupported_incompat_flags_are_skipped() {
        let payload = payload_of(&attitude(), MavlinkVersion::V2);
        let sysid32 = v2_frame(0, 30, &payload, 0x02);
        let (frames, _) = decode_all(&[sysid32, encode(header(1), &heartbeat())].concat());
        assert_eq!(frames.len(), 1);
        assert_eq!(decoded(&frames[0]), heartbeat());
    }

    fn proptest_config() -> ProptestConfig {
        ProptestConfig {
            cases: 256,
            rng_seed: RngSeed::Fixed(0x5EED_B11B),
            failure_persistence: None,
            ..ProptestConfig::default()
        }
    }

    /// Noise biased towards STX bytes so that false starts are common.
    fn noise() -> impl Strategy<Value = Vec<u8>> {
        prop::collection::vec(
            prop_oneof![3 => any::<u8>(), 1 => Just(0xFD), 1 => Just(0xFE)],
            0..64,
        )
    }

    proptest! {
        #![proptest_config(proptest_config())]

        #[test]
        fn random_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..4096), chunk in 1usize..300) {
            let mut decoder = FrameDecoder::new();
            for piece in bytes.chunks(chunk) {
                decoder.push(piece);
                while let Some(frame) = decoder.next_frame() {
                    let _ = frame.decode();
                    let _ = frame.target();
                }
            }
            let stats = decoder.stats();
            prop_assert!(stats.bytes_discarded + decoder.buffered() as u64 <= bytes.len() as u64);
            let _ = RawFrame::from_bytes(bytes);
        }

        #[test]
        fn frames_in_noise_are_all_recovered(
            parts in prop::collection::vec((noise(), 0usize..6, any::<u8>(), any::<bool>()), 1..12),
            tail in noise(),
            chunk in 1usize..200,
        ) {
            let mut stream = Vec::new();
            let mut want = Vec::new();
            for (noise, which, seq, v1) in &parts {
                stream.extend_from_slice(noise);
                let msg = &messages()[*which];
                // Only messages without MAVLink 2 extensions survive a MAVLink 1 round trip.
                let frame = if *v1 && *which < 2 { v1_frame(*seq, msg) } else { encode(header(*seq), msg) };
                stream.extend_from_slice(&frame);
                want.push(frame);
            }
            stream.extend_from_slice(&tail);
            // A false start in the tail may announce up to 280 bytes; give it enough to fail.
            stream.extend_from_slice(&[0u8; 300]);
            let mut decoder = FrameDecoder::new();
            let mut got = Vec::new();
            for piece in stream.chunks(chunk) {
                decoder.push(piece);
                while let Some(frame) = decoder.next_frame() {
                    got.push(frame.bytes);
                }
            }
            // Every valid frame comes out, in order (noise could in theory forge a CRC-valid frame,
            // so compare as a subsequence).
            let mut rest = got.iter();
            for frame in &want {
                prop_assert!(rest.any(|g| g == frame), "lost a frame");
            }
            prop_assert_eq!(decoder.buffered(), 0);
        }
    }
}

/// Endpoint specs as written on the command line: parsing, display, errors.
mod endpoint_specs {
    use super::*;

    #[test]
    fn spec_parsing_matrix_round_trips() {
        let cases = [
            (
                "udpout:127.0.0.1:14550",
                EndpointSpec::UdpOut("127.0.0.1:14550".into()),
            ),
            (
                "udpin:0.0.0.0:14551",
                EndpointSpec::UdpIn("0.0.0.0:14551".into()),
            ),
            (
                "udpin:127.0.0.1:0",
                EndpointSpec::UdpIn("127.0.0.1:0".into()),
            ),
            (
                "tcpin:127.0.0.1:5760",
                EndpointSpec::TcpIn("127.0.0.1:5760".into()),
            ),
            ("tcpout:host:5760", EndpointSpec::TcpOut("host:5760".into())),
            (
                "udpout:[::1]:14550",
                EndpointSpec::UdpOut("[::1]:14550".into()),
            ),
            (
                "serial:/dev/ttyUSB0:115200",
                EndpointSpec::Serial {
                    path: "/dev/ttyUSB0".into(),
                    baud: 115_200,
                },
            ),
            (
                "serial:/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0:57600",
                EndpointSpec::Serial {
                    path: "/dev/serial/by-path/pci-0000:00:14.0-usb-0:1:1.0".into(),
                    baud: 57_600,
                },
            ),
        ];
        for (text, want) in cases {
            let got: EndpointSpec = text.parse().unwrap_or_else(|e| panic!("{text}: {e}"));
            assert_eq!(got, want, "{text}");
            assert_eq!(got.to_string(), text, "Display round-trips");
            assert_eq!(got.to_string().parse::<EndpointSpec>(), Ok(got));
        }
    }

    #[test]
    fn spec_errors_name_the_bad_part() {
        type IsExpected = fn(&SpecError) -> bool;
        let cases: [(&str, IsExpected, &str); 11] = [
            (
                "",
                |e| matches!(e, SpecError::MissingScheme { .. }),
                "missing scheme",
            ),
            (
                "127.0.0.1",
                |e| matches!(e, SpecError::MissingScheme { .. }),
                "missing scheme",
            ),
            (
                "udp:127.0.0.1:14550",
                |e| matches!(e, SpecError::UnknownScheme { scheme, .. } if scheme == "udp"),
                "unknown scheme `udp`",
            ),
            (
                "udpout:127.0.0.1",
                |e| matches!(e, SpecError::MissingPort { .. }),
                "missing port",
            ),
            (
                "tcpin:127.0.0.1:",
                |e| matches!(e, SpecError::MissingPort { .. }),
                "missing port",
            ),
            (
                "udpout::14550",
                |e| matches!(e, SpecError::MissingHost { .. }),
                "missing host",
            ),
            (
                "udpin:0.0.0.0:70000",
                |e| matches!(e, SpecError::BadPort { port, .. } if port == "70000"),
                "bad port `70000`",
            ),
            (
                "tcpout:127.0.0.1:0",
                |e| matches!(e, SpecError::ZeroDestinationPort { .. }),
                "port 0",
            ),
            (
                "serial:/dev/ttyUSB0",
                |e| matches!(e, SpecError::MissingBaud { .. }),
                "missing baud rate",
            ),
            (
                "serial:/dev/ttyUSB0:fast",
                |e| matches!(e, SpecError::BadBaud { baud, .. } if baud == "fast"),
                "bad baud rate `fast`",
            ),
            (
                "serial::115200",
                |e| matches!(e, SpecError::MissingDevice { .. }),
                "missing device",
            ),
        ];
        for (text, is_expected, message) in cases {
            let err = text.parse::<EndpointSpec>().expect_err(text);
            assert!(is_expected(&err), "{text}: got {err:?}");
            let shown = err.to_string();
            assert!(
                shown.contains(message),
                "{text}: `{shown}` should say `{message}`"
            );
            assert!(
                shown.contains(&format!("`{text}`")),
                "{text}: `{shown}` should quote the spec"
            );
        }
        assert!(matches!(
            "serial:/dev/ttyUSB0:0".parse::<EndpointSpec>(),
            Err(SpecError::BadBaud { .. })
        ));
        let err = "udpin:0.0.0.0:x"
            .parse::<EndpointSpec>()
            .expect_err("bad port");
        assert!(
            std::error::Error::source(&err).is_some(),
            "parse error kept as source"
        );
    }

    #[test]
    fn open_reports_which_endpoint_failed() {
        let err = Endpoint::open(&spec("serial:/nonexistent/ttyBLIMP:115200"))
            .expect_err("no such device");
        let shown = err.to_string();
        assert!(
            shown.contains("serial:/nonexistent/ttyBLIMP:115200"),
            "{shown}"
        );
        assert!(std::error::Error::source(&err).is_some());

        let taken = Endpoint::open(&spec("udpin:127.0.0.1:0")).expect("bind");
        let port = taken.local_addr().expect("bound").port();
        let again = spec(&format!("udpin:127.0.0.1:{port}"));
        let err = Endpoint::open(&again).expect_err("port in use");
        assert!(
            err.to_string().contains(&format!("127.0.0.1:{port}")),
            "{err}"
        );
    }
}

/// `udpin` and `udpout` endpoints over loopback.
mod udp {
    use super::*;

    #[test]
    fn udpin_and_udpout_exchange_on_loopback() {
        let mut server = Endpoint::open(&spec("udpin:127.0.0.1:0")).expect("udpin");
        let addr = server.local_addr().expect("bound");
        assert_ne!(addr.port(), 0);

        // No peer yet: nothing is sent, and that is not an error.
        server
            .send(&encode(header(0), &heartbeat()))
            .expect("send to nobody");
        assert_eq!(server.stats().frames_out, 0);
        assert_eq!(server.stats().peers, 0);

        let to_server = spec(&format!("udpout:{addr}"));
        let mut gcs_a = Endpoint::open(&to_server).expect("udpout a");
        let mut gcs_b = Endpoint::open(&to_server).expect("udpout b");
        gcs_a
            .send(&encode(header(1), &command_long()))
            .expect("send a");
        gcs_b
            .send(&encode(header(2), &mission_item()))
            .expect("send b");

        let got = poll_until(&mut [&mut server], |r, _| r[0].len() == 2);
        let mut seqs: Vec<u8> = got[0].iter().map(|f| f.sequence).collect();
        seqs.sort_unstable();
        assert_eq!(seqs, [1, 2]);
        assert_eq!(server.stats().peers, 2);
        assert_eq!(server.stats().frames_in, 2);

        // udpin replies to every peer it has heard from.
        let reply = encode(header(3), &attitude());
        server.send(&reply).expect("reply");
        assert_eq!(server.stats().frames_out, 2);
        let got = poll_until(&mut [&mut gcs_a, &mut gcs_b], |r, _| {
            r.iter().all(|f| !f.is_empty())
        });
        for frames in &got {
            assert_eq!(frames.len(), 1);
            assert_eq!(frames[0].bytes, reply);
        }
        let stats = gcs_a.stats();
        assert_eq!((stats.frames_out, stats.frames_in, stats.peers), (1, 1, 1));
        assert_eq!(stats.bytes_in, reply.len() as u64);
    }

    #[test]
    fn udp_peers_get_separate_decoders() {
        // Two senders each deliver half a frame; neither half may be glued to the other's.
        let mut server = Endpoint::open(&spec("udpin:127.0.0.1:0")).expect("udpin");
        let addr = server.local_addr().expect("bound");
        let a = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind a");
        let b = std::net::UdpSocket::bind("127.0.0.1:0").expect("bind b");
        let frame = encode(header(4), &heartbeat());
        let (head, tail) = frame.split_at(6);
        a.send_to(head, addr).expect("a head");
        b.send_to(tail, addr).expect("b tail");
        b.send_to(&frame, addr).expect("b whole");
        let got = poll_until(&mut [&mut server], |_, e| {
            e[0].stats().bytes_in == (frame.len() * 2) as u64
        });
        assert_eq!(got[0].len(), 1);
        a.send_to(tail, addr).expect("a tail");
        let got = poll_until(&mut [&mut server], |r, _| r[0].len() == 1);
        assert_eq!(got[0][0].bytes, frame);
    }
}

/// `tcpin` (many clients) and `tcpout` (reconnecting) endpoints over loopback.
mod tcp {
    use super::*;

    #[test]
    fn tcpin_serves_two_clients() {
        let mut server = Endpoint::open(&spec("tcpin:127.0.0.1:0")).expect("tcpin");
        let addr = server.local_addr().expect("bound");
        let to_server = spec(&format!("tcpout:{addr}"));
        let mut a = Endpoint::open(&to_server).expect("client a");
        let mut b = Endpoint::open(&to_server).expect("client b");
        poll_until(&mut [&mut server, &mut a, &mut b], |_, e| {
            e[0].stats().peers == 2 && e[1].stats().peers == 1 && e[2].stats().peers == 1
        });

        a.send(&encode(header(1), &command_long()))
            .expect("a sends");
        b.send(&encode(header(2), &heartbeat())).expect("b sends");
        let got = poll_until(&mut [&mut server], |r, _| r[0].len() == 2);
        let mut seqs: Vec<u8> = got[0].iter().map(|f| f.sequence).collect();
        seqs.sort_unstable();
        assert_eq!(seqs, [1, 2]);

        let reply = encode(header(3), &attitude());
        server.send(&reply).expect("broadcast");
        let got = poll_until(&mut [&mut a, &mut b], |r, _| {
            r.iter().all(|f| !f.is_empty())
        });
        assert!(got.iter().all(|f| f.len() == 1 && f[0].bytes == reply));

        // A client that goes away is dropped, the other keeps being served.
        drop(a);
        poll_until(&mut [&mut server], |_, e| e[0].stats().peers == 1);
        assert_eq!(server.stats().disconnects, 1);
        server.send(&reply).expect("send after a client left");
        let got = poll_until(&mut [&mut b], |r, _| !r[0].is_empty());
        assert_eq!(got[0][0].bytes, reply);
    }

    #[test]
    fn tcpout_reconnects_after_server_restart() {
        let mut server = Endpoint::open(&spec("tcpin:127.0.0.1:0")).expect("tcpin");
        let addr = server.local_addr().expect("bound");
        let mut client = Endpoint::open(&spec(&format!("tcpout:{addr}"))).expect("tcpout");
        poll_until(&mut [&mut server, &mut client], |_, e| {
            e[0].stats().peers == 1 && e[1].stats().peers == 1
        });
        client.send(&encode(header(1), &heartbeat())).expect("send");
        poll_until(&mut [&mut server], |r, _| r[0].len() == 1);

        // GIVEN the server goes away
        drop(server);
        poll_until(&mut [&mut client], |_, e| e[0].stats().disconnects == 1);
        // WHEN the client sends while disconnected THEN the frame is dropped and counted
        assert_eq!(client.stats().peers, 0);
        let before = client.stats().dropped_out;
        client
            .send(&encode(header(2), &heartbeat()))
            .expect("send while down");
        assert_eq!(client.stats().dropped_out, before + 1);
        // Let at least one reconnect attempt fail against the closed port.
        poll_until(&mut [&mut client], |_, e| {
            e[0].stats().connect_failures >= 1
        });
        assert_eq!(client.stats().peers, 0);
        assert_eq!(client.local_addr(), None);

        // WHEN the server comes back on the same port THEN the client reconnects by itself
        let mut server = Endpoint::open(&spec(&format!("tcpin:{addr}"))).expect("rebind");
        poll_until(&mut [&mut server, &mut client], |_, e| {
            e[0].stats().peers == 1 && e[1].stats().peers == 1
        });
        client
            .send(&encode(header(3), &attitude()))
            .expect("send after reconnect");
        let got = poll_until(&mut [&mut server], |r, _| r[0].len() == 1);
        assert_eq!(decoded(&got[0][0]), attitude());
        server
            .send(&encode(header(4), &heartbeat()))
            .expect("server sends");
        let got = poll_until(&mut [&mut client], |r, _| r[0].len() == 1);
        assert_eq!(got[0][0].sequence, 4);
    }
}

/// `serial` endpoints on a pseudo-terminal pair.
mod serial_pty {
    use super::*;

    #[test]
    fn serial_over_a_pseudo_terminal() {
        use nix::fcntl::{FcntlArg, OFlag, fcntl};

        let pty = nix::pty::openpty(None, None).expect("openpty");
        let slave_path = nix::unistd::ttyname(&pty.slave).expect("ttyname");
        let text = format!("serial:{}:115200", slave_path.display());
        let mut port = Endpoint::open(&spec(&text)).expect("open the pty slave as a serial port");
        assert_eq!(port.local_addr(), None);
        assert_eq!(port.stats().peers, 1);
        fcntl(pty.master.as_raw_fd(), FcntlArg::F_SETFL(OFlag::O_NONBLOCK))
            .expect("non-blocking master");
        let mut master = File::from(pty.master);

        // Gondola -> base: frames written on the master come out of the endpoint, even in pieces.
        let sent: Vec<Vec<u8>> = (0..3).map(|i| encode(header(i), &distance())).collect();
        let stream = sent.concat();
        let (first, second) = stream.split_at(20);
        master.write_all(first).expect("write master");
        let early = poll_until(&mut [&mut port], |_, e| e[0].stats().bytes_in == 20);
        assert!(early[0].is_empty(), "20 bytes are less than one frame");
        master.write_all(second).expect("write master");
        let got = poll_until(&mut [&mut port], |r, _| r[0].len() == 3);
        let bytes: Vec<Vec<u8>> = got[0].iter().map(|f| f.bytes.clone()).collect();
        assert_eq!(bytes, sent);

        // Base -> gondola: frames sent through the endpoint arrive on the master.
        let command = encode(header(9), &actuators());
        port.send(&command).expect("serial send");
        let deadline = Instant::now() + TIMEOUT;
        let mut decoder = FrameDecoder::new();
        let frame = loop {
            let mut buf = [0u8; 512];
            match master.read(&mut buf) {
                Ok(n) => decoder.push(&buf[..n]),
                Err(e) if e.kind() == ErrorKind::WouldBlock => {}
                Err(e) => panic!("read master: {e}"),
            }
            if let Some(frame) = decoder.next_frame() {
                break frame;
            }
            assert!(Instant::now() < deadline, "timed out reading the master");
            std::thread::sleep(Duration::from_millis(5));
        };
        assert_eq!(frame.bytes, command);
        assert_eq!(port.stats().frames_out, 1);
        assert_eq!(port.stats().bytes_out, command.len() as u64);
    }
}

/// tlog files: written, read back, truncated.
mod tlog {
    use super::*;

    fn sample_records() -> Vec<(u64, Vec<u8>)> {
        let payload = payload_of(&attitude(), MavlinkVersion::V2);
        vec![
            (1_700_000_000_000_000, encode(header(0), &heartbeat())),
            (1_700_000_000_033_333, v1_frame(1, &attitude())),
            (1_700_000_000_066_666, v2_frame(2, 30, &payload, 0x01)),
            (1_700_000_000_100_000, encode(header(3), &mission_item())),
        ]
    }

    #[test]
    fn tlog_write_then_read_back() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("flight.tlog");
        let records = sample_records();
        let mut writer = TlogWriter::create(&path).expect("create");
        for (t, frame) in &records {
            writer.write(*t, frame).expect("write");
        }
        writer.flush().expect("flush");

        // The bytes are exactly MAVProxy's layout: big-endian u64 then the frame.
        let raw = std::fs::read(&path).expect("read file");
        assert_eq!(&raw[..8], &records[0].0.to_be_bytes());
        assert_eq!(&raw[8..8 + records[0].1.len()], &records[0].1[..]);
        let total: usize = records.iter().map(|(_, f)| 8 + f.len()).sum();
        assert_eq!(raw.len(), total);

        let back: Vec<(u64, RawFrame)> = TlogReader::open(&path)
            .expect("open")
            .collect::<Result<_, _>>()
            .expect("all records read");
        assert_eq!(back.len(), records.len());
        for ((t, frame), (want_t, want)) in back.iter().zip(&records) {
            assert_eq!(t, want_t);
            assert_eq!(&frame.bytes, want);
            frame.decode().expect("every logged frame decodes");
        }
        assert_eq!(back[1].1.version, MavlinkVersion::V1);
        assert!(back[2].1.is_signed());
    }

    #[test]
    fn tlog_truncated_file_is_a_clear_error() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("crash.tlog");
        let records = sample_records();
        let mut writer = TlogWriter::create(&path).expect("create");
        for (t, frame) in &records {
            writer.write(*t, frame).expect("write");
        }
        writer.flush().expect("flush");
        drop(writer);
        let full = std::fs::read(&path).expect("read");
        let last_offset = (full.len() - 8 - records[3].1.len()) as u64;

        for cut in [1, 5, records[3].1.len() + 3, records[3].1.len() + 8 - 1] {
            std::fs::write(&path, &full[..full.len() - cut]).expect("truncate");
            let mut reader = TlogReader::open(&path).expect("open");
            for _ in 0..3 {
                reader.next().expect("record").expect("intact record");
            }
            let err = reader.next().expect("an item").expect_err("truncated");
            match &err {
                TlogError::Truncated { offset, .. } => {
                    assert_eq!(*offset, last_offset, "cut {cut}")
                }
                other => panic!("cut {cut}: expected Truncated, got {other:?}"),
            }
            let shown = err.to_string();
            assert!(
                shown.contains("truncated") && shown.contains("crash.tlog"),
                "{shown}"
            );
            assert!(reader.next().is_none(), "the iterator ends after an error");
        }
    }

    #[test]
    fn tlog_rejects_garbage_and_non_frames() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("garbage.tlog");
        std::fs::write(&path, [0u8, 0, 0, 0, 0, 0, 0, 1, 0x55, 1, 2, 3]).expect("write");
        let mut reader = TlogReader::open(&path).expect("open");
        let err = reader.next().expect("an item").expect_err("not a frame");
        assert!(matches!(
            err,
            TlogError::Frame {
                offset: 0,
                source: FrameError::BadStx { byte: 0x55 },
                ..
            }
        ));
        assert!(reader.next().is_none());

        let mut writer = TlogWriter::create(&path).expect("create");
        assert!(matches!(
            writer.write(0, b"not a frame"),
            Err(TlogError::Frame { .. })
        ));
        let mut short = encode(header(0), &heartbeat());
        short.pop();
        assert!(matches!(
            writer.write(0, &short),
            Err(TlogError::Frame { .. })
        ));

        let missing = dir.path().join("missing").join("x.tlog");
        let err = TlogReader::open(&missing).expect_err("no such file");
        assert!(err.to_string().contains("x.tlog"), "{err}");
    }
}
