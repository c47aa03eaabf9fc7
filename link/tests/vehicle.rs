//! The vehicle services as a state machine, driven message by message with a virtual clock.

use std::time::Duration;

use link::frame::{RawFrame, encode};
use link::router::unsupported_command_ack;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use missions::{MissionType, RawItem, StoredPlan};
use proptest::prelude::*;
use vehicle::params::Settings;
use vehicle::{CameraHealth, ImuSample, StepInput, Vehicle, VehicleConfig, VehicleEvent};

const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

fn ready_input() -> StepInput {
    StepInput {
        pose: autopilot::PoseEstimate {
            position_ned_m: [0.0, 0.0, 0.0],
            ..Default::default()
        },
        pose_valid: true,
        laser_range_m: Some(0.0),
        laser_limits_m: Some((0.04, 4.0)),
        gondola_online: true,
        ..Default::default()
    }
}

fn vehicle() -> Vehicle {
    let mut v = Vehicle::new(VehicleConfig::default(), Settings::default());
    v.step(Duration::ZERO, &ready_input());
    drain(&mut v);
    v
}

fn drain(v: &mut Vehicle) -> Vec<MavMessage> {
    let mut out = Vec::new();
    while let Some(m) = v.poll_transmit() {
        out.push(m);
    }
    out
}

fn command(cmd: MavCmd, params: [f32; 7], confirmation: u8) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: params[0],
        param2: params[1],
        param3: params[2],
        param4: params[3],
        param5: params[4],
        param6: params[5],
        param7: params[6],
        command: cmd,
        target_system: 1,
        target_component: 1,
        confirmation,
    })
}

fn acks(out: &[MavMessage]) -> Vec<(MavCmd, MavResult)> {
    out.iter()
        .filter_map(|m| match m {
            MavMessage::COMMAND_ACK(a) => Some((a.command, a.result)),
            _ => None,
        })
        .collect()
}

fn heartbeat(out: &[MavMessage]) -> Option<HEARTBEAT_DATA> {
    out.iter().rev().find_map(|m| match m {
        MavMessage::HEARTBEAT(h) => Some(h.clone()),
        _ => None,
    })
}

fn square() -> Vec<RawItem> {
    [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
        .iter()
        .enumerate()
        .map(|(i, (n, e))| RawItem {
            seq: i as u16,
            frame: 1,
            command: 16,
            current: i == 0,
            autocontinue: true,
            params: [0.0, 0.25, 0.0, f32::NAN],
            x: (n * 1e4) as i32,
            y: (e * 1e4) as i32,
            z: -1.8,
            mission_type: MissionType::Mission,
        })
        .collect()
}

#[test]
fn heartbeat_says_airship_generic_px4_layout_and_armed_state() {
    let mut v = vehicle();
    v.step(Duration::from_secs(2), &ready_input());
    let hb = heartbeat(&drain(&mut v)).expect("heartbeat");
    assert_eq!(hb.mavtype, MavType::MAV_TYPE_AIRSHIP);
    assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_GENERIC);
    assert_eq!(hb.mavlink_version, 3);
    assert!(
        !hb.base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)
    );
    assert!(
        hb.base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    );
    assert_eq!(hb.custom_mode, (4 << 16) | (3 << 24), "hold = AUTO/LOITER");
    v.handle_message(
        Duration::from_secs(2),
        &GCS,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ),
    );
    let out = drain(&mut v);
    assert_eq!(
        acks(&out),
        vec![(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_ACCEPTED
        )]
    );
    v.step(Duration::from_millis(2100), &ready_input());
    let hb = heartbeat(&drain(&mut v)).expect("heartbeat on change");
    assert!(
        hb.base_mode
            .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)
    );
}

#[test]
fn arming_is_denied_with_a_reason_when_a_sensor_is_missing() {
    let cases: [(Spoil, &str); 5] = [
        (|i| i.gondola_online = false, "gondola silent"),
        (|i| i.camera = CameraHealth::NoFrames, "no camera frames"),
        (
            |i| {
                i.camera = CameraHealth::WrongSize {
                    frame_px: [640, 480],
                    model_px: [128, 128],
                }
            },
            "camera 640x480 but model for 128x128",
        ),
        (|i| i.pose_valid = false, "no valid localization"),
        (|i| i.laser_range_m = None, "no laser height"),
    ];
    for (spoil, reason) in cases {
        arming_denied(spoil, reason);
    }
}

/// Makes a ready input unready in one way.
type Spoil = fn(&mut StepInput);

fn arming_denied(spoil: Spoil, reason: &str) {
    let mut v = vehicle();
    let mut input = ready_input();
    spoil(&mut input);
    v.step(Duration::from_millis(100), &input);
    drain(&mut v);
    v.handle_message(
        Duration::from_millis(100),
        &GCS,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ),
    );
    let out = drain(&mut v);
    assert_eq!(
        acks(&out),
        vec![(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            MavResult::MAV_RESULT_DENIED
        )]
    );
    // The reason may come in several 50-character chunks.
    let text: String = out
        .iter()
        .filter_map(|m| match m {
            MavMessage::STATUSTEXT(t) => Some(
                String::from_utf8_lossy(&t.text[..])
                    .trim_end_matches('\0')
                    .to_string(),
            ),
            _ => None,
        })
        .collect();

    assert!(text.contains(reason), "{text:?} does not say {reason:?}");
    assert!(!v.autopilot().armed());
}

#[test]
fn retries_with_confirmation_are_answered_without_running_twice() {
    let mut v = vehicle();
    let arm = |c| {
        command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            c,
        )
    };
    v.handle_message(Duration::from_millis(10), &GCS, &arm(0));
    let first = drain(&mut v);
    let events: Vec<VehicleEvent> = std::iter::from_fn(|| v.poll_event()).collect();
    assert_eq!(
        events
            .iter()
            .filter(|e| matches!(e, VehicleEvent::Armed(true)))
            .count(),
        1
    );
    v.handle_message(Duration::from_millis(20), &GCS, &arm(1));
    let second = drain(&mut v);
    assert_eq!(acks(&first), acks(&second));
    let again: Vec<VehicleEvent> = std::iter::from_fn(|| v.poll_event()).collect();
    assert!(
        !again.iter().any(|e| matches!(e, VehicleEvent::Armed(_))),
        "retry must not re-run: {again:?}"
    );
}

#[test]
fn unknown_commands_get_unsupported_even_when_the_dialect_cannot_decode_them() {
    // A command number the common dialect does not know: the frame cannot be decoded, so the
    // router answers from the raw payload.
    let mut bytes = encode(GCS, &command(MavCmd::MAV_CMD_NAV_WAYPOINT, [0.0; 7], 0));
    // Patch the command field (payload offset 28) to 31999 and fix the CRC.
    let payload_start = 10;
    bytes[payload_start + 28..payload_start + 30].copy_from_slice(&31999u16.to_le_bytes());
    let len = bytes.len();
    let crc = mavlink::calculate_crc(&bytes[1..len - 2], 152);
    bytes[len - 2..].copy_from_slice(&crc.to_le_bytes());
    let frame = RawFrame::from_bytes(bytes).expect("frame");
    assert!(
        frame.decode().is_err(),
        "31999 must not decode in the common dialect"
    );
    let ack = unsupported_command_ack(&frame, 1, 1, 0).expect("ack");
    let ack = RawFrame::from_bytes(ack).expect("ack frame");
    let payload = ack.payload();
    assert_eq!(u16::from_le_bytes([payload[0], payload[1]]), 31999);
    assert_eq!(payload[2], MavResult::MAV_RESULT_UNSUPPORTED as u8);
    assert!(ack.check_crc().is_ok());
    // Known but unimplemented commands are answered by the vehicle itself.
    let mut v = vehicle();
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(MavCmd::MAV_CMD_DO_SET_SERVO, [0.0; 7], 0),
    );
    assert_eq!(
        acks(&drain(&mut v)),
        vec![(
            MavCmd::MAV_CMD_DO_SET_SERVO,
            MavResult::MAV_RESULT_UNSUPPORTED
        )]
    );
}

#[test]
fn mavsdk_style_set_mode_and_mission_start() {
    let mut v = vehicle();
    v.load_plan(MissionType::Mission, StoredPlan::new(square()))
        .expect("plan");
    // Mission mode without arming: allowed (motors stay off), reported in the heartbeat.
    let base = f32::from(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits());
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [base, 4.0, 4.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ),
    );
    assert_eq!(
        acks(&drain(&mut v)),
        vec![(MavCmd::MAV_CMD_DO_SET_MODE, MavResult::MAV_RESULT_ACCEPTED)]
    );
    assert_eq!(v.mode().custom_mode(), (4 << 16) | (4 << 24));
    // An unknown PX4 mode is unsupported.
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [base, 9.0, 9.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ),
    );
    assert_eq!(
        acks(&drain(&mut v)),
        vec![(
            MavCmd::MAV_CMD_DO_SET_MODE,
            MavResult::MAV_RESULT_UNSUPPORTED
        )]
    );
}

#[test]
fn a_geofence_breach_triggers_return() {
    let mut v = vehicle();
    // Inclusion polygon: a 2 m square around the origin (local NED vertices).
    let fence: Vec<RawItem> = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
        .iter()
        .enumerate()
        .map(|(i, (n, e))| RawItem {
            seq: i as u16,
            frame: 1,
            command: 5001, // NAV_FENCE_POLYGON_VERTEX_INCLUSION
            current: false,
            autocontinue: true,
            params: [4.0, 0.0, 0.0, 0.0],
            x: (n * 1e4) as i32,
            y: (e * 1e4) as i32,
            z: 0.0,
            mission_type: MissionType::Fence,
        })
        .collect();
    v.load_plan(MissionType::Fence, StoredPlan::new(fence))
        .expect("fence");
    let mut input = ready_input();
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ),
    );
    input.pose.position_ned_m = [0.5, 0.0, -1.5];
    v.step(Duration::from_millis(100), &input);
    assert_eq!(v.mode().name(), "Hold");
    input.pose.position_ned_m = [1.5, 0.0, -1.5];
    v.step(Duration::from_millis(200), &input);
    assert_eq!(
        v.mode().name(),
        "Return",
        "breach must start the fence action"
    );
    // A reposition outside the fence is denied.
    let (lat, lon, _) = v.config().origin.to_global([3.0, 0.0, 0.0]);
    v.handle_message(
        Duration::from_millis(300),
        &GCS,
        &command(
            MavCmd::MAV_CMD_DO_REPOSITION,
            [-1.0, 0.0, 0.0, f32::NAN, lat as f32, lon as f32, 1.5],
            0,
        ),
    );
    assert!(
        acks(&drain(&mut v))
            .contains(&(MavCmd::MAV_CMD_DO_REPOSITION, MavResult::MAV_RESULT_DENIED))
    );
}

#[test]
fn request_message_answers_after_the_ack() {
    let mut v = vehicle();
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [148.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ),
    );
    let out = drain(&mut v);
    let ack_at = out
        .iter()
        .position(|m| matches!(m, MavMessage::COMMAND_ACK(_)))
        .expect("ack");
    let ver_at = out
        .iter()
        .position(|m| matches!(m, MavMessage::AUTOPILOT_VERSION(_)))
        .expect("version");
    assert!(ack_at < ver_at);
    let MavMessage::AUTOPILOT_VERSION(ver) = &out[ver_at] else {
        unreachable!()
    };
    for cap in [
        MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2,
        MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_INT,
        MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT,
        MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
        MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_FENCE,
        MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_RALLY,
    ] {
        assert!(ver.capabilities.contains(cap), "{cap:?}");
    }
    // AVAILABLE_MODES: all of them, numbered 1..=n.
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_REQUEST_MESSAGE,
            [435.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ),
    );
    let modes: Vec<AVAILABLE_MODES_DATA> = drain(&mut v)
        .into_iter()
        .filter_map(|m| match m {
            MavMessage::AVAILABLE_MODES(a) => Some(a),
            _ => None,
        })
        .collect();
    // Manual, Takeoff, Hold, Mission, Guided, Return, Land.
    assert_eq!(modes.len(), 7);
    assert!(
        modes
            .iter()
            .enumerate()
            .all(|(i, m)| usize::from(m.mode_index) == i + 1 && usize::from(m.number_modes) == 7)
    );
}

/// 10 s of 50 Hz IMU samples arriving two or one at a time with the 30 Hz control step (as the
/// simulator delivers them), ATTITUDE at `interval_us`: how many went out, and what
/// GET_MESSAGE_INTERVAL said.
#[allow(deprecated)] // GET_MESSAGE_INTERVAL: superseded, still what ground stations send
fn attitude_on_imu(interval_us: f32) -> (usize, Option<i32>) {
    let mut v = vehicle();
    let set = |v: &mut Vehicle, id: f32, us: f32| {
        v.handle_message(
            Duration::ZERO,
            &GCS,
            &command(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [id, us, 0.0, 0.0, 0.0, 0.0, 0.0],
                0,
            ),
        );
    };
    set(&mut v, 30.0, interval_us);
    let mut attitudes = 0;
    let mut sample_ms = 0u32;
    for step in 1..=300u64 {
        let now = Duration::from_micros(step * 33_333);
        while u64::from(sample_ms) * 1000 <= now.as_micros() as u64 {
            v.imu_sample(
                now,
                &ImuSample {
                    time_boot_ms: 5_000 + sample_ms,
                    roll_rad: 0.01,
                    ..Default::default()
                },
            );
            sample_ms += 20;
        }
        v.step(now, &ready_input());
        attitudes += drain(&mut v)
            .iter()
            .filter(|m| matches!(m, MavMessage::ATTITUDE(_)))
            .count();
    }
    v.handle_message(
        Duration::from_secs(10),
        &GCS,
        &command(
            MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL,
            [30.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ),
    );
    let said = drain(&mut v).into_iter().find_map(|m| match m {
        MavMessage::MESSAGE_INTERVAL(mi) if mi.message_id == 30 => Some(mi.interval_us),
        _ => None,
    });
    (attitudes, said)
}

#[test]
fn attitude_goes_out_at_the_imu_rate_paced_on_sample_time() {
    // 10 s: 50 Hz is 500 samples (one or two per control step).
    let (n, said) = attitude_on_imu(20_000.0);
    assert!((495..=501).contains(&n), "{n} ATTITUDE at 50 Hz");
    assert_eq!(said, Some(20_000));
    // Faster than the IMU: granted at its rate.
    let (n, said) = attitude_on_imu(5_000.0);
    assert!((495..=501).contains(&n), "{n}");
    assert_eq!(said, Some(20_000));
    // Between: 40 Hz out of 50 Hz samples.
    let (n, said) = attitude_on_imu(25_000.0);
    assert!((390..=405).contains(&n), "{n} ATTITUDE at 40 Hz");
    assert_eq!(said, Some(25_000));
    // 30 Hz, the default rate.
    let (n, _) = attitude_on_imu(33_333.0);
    assert!((292..=305).contains(&n), "{n} ATTITUDE at 30 Hz");
}

#[test]
fn without_imu_samples_attitude_comes_with_the_control_step() {
    let mut v = vehicle();
    let mut n = 0;
    for step in 1..=300u64 {
        v.step(Duration::from_micros(step * 33_333), &ready_input());
        n += drain(&mut v)
            .iter()
            .filter(|m| matches!(m, MavMessage::ATTITUDE(_)))
            .count();
    }
    assert!((295..=301).contains(&n), "{n}");
}

#[test]
fn set_message_interval_changes_the_pose_rate() {
    let mut v = vehicle();
    // LOCAL_POSITION_NED every 200 ms instead of every step.
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            [32.0, 200_000.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            0,
        ),
    );
    drain(&mut v);
    let mut n = 0;
    for i in 1..=60u64 {
        v.step(Duration::from_millis(i * 1000 / 30), &ready_input());
        n += drain(&mut v)
            .iter()
            .filter(|m| matches!(m, MavMessage::LOCAL_POSITION_NED(_)))
            .count();
    }
    assert!((9..=11).contains(&n), "2 s at 5 Hz: {n}");
}

fn arbitrary_message() -> impl Strategy<Value = MavMessage> {
    // Valid messages with random, often wrong, contents.
    prop_oneof![
        (any::<u16>(), any::<u8>(), any::<u8>()).prop_map(|(count, t, c)| {
            MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                count,
                target_system: t % 3,
                target_component: c % 3,
                mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                opaque_id: 0,
            })
        }),
        (
            any::<u16>(),
            any::<i32>(),
            any::<i32>(),
            any::<f32>(),
            0u8..12,
            any::<u16>()
        )
            .prop_map(|(seq, x, y, z, frame, cmd)| {
                MavMessage::MISSION_ITEM_INT(MISSION_ITEM_INT_DATA {
                    seq: seq % 6,
                    x,
                    y,
                    z,
                    frame: missions::mav_frame(frame).unwrap_or(MavFrame::MAV_FRAME_GLOBAL),
                    command: missions::mav_cmd(cmd % 300).unwrap_or(MavCmd::MAV_CMD_NAV_WAYPOINT),
                    target_system: 1,
                    target_component: 1,
                    mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                    ..Default::default()
                })
            }),
        (0u16..600, prop::array::uniform7(any::<f32>()), any::<u8>()).prop_map(|(cmd, p, conf)| {
            command(
                missions::mav_cmd(cmd).unwrap_or(MavCmd::MAV_CMD_DO_SET_MODE),
                p,
                conf,
            )
        }),
        (any::<f32>(), 0usize..40).prop_map(|(value, i)| MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: 1,
            target_component: 1,
            param_id: ["DIST_KP", "HGT_KI", "NOPE", "FS_GCS_ACTION", ""][i % 5].into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        })),
        (any::<f32>(), any::<f32>(), any::<f32>(), any::<u16>()).prop_map(|(x, y, z, mask)| {
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
                x,
                y,
                z,
                type_mask: PositionTargetTypemask::from_bits_truncate(mask),
                target_system: 1,
                target_component: 1,
                coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
                ..Default::default()
            })
        }),
        (any::<i16>(), any::<i16>(), any::<i16>()).prop_map(
            |(x, z, r)| MavMessage::MANUAL_CONTROL(MANUAL_CONTROL_DATA {
                x,
                z,
                r,
                target: 1,
                ..Default::default()
            })
        ),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, failure_persistence: None, ..ProptestConfig::default() })]

    /// Random valid-but-wrong messages never panic the vehicle, every command gets an answer,
    /// the stored mission is only ever replaced by a whole validated plan, and the motor
    /// commands stay in range.
    #[test]
    fn random_messages_never_break_the_vehicle(msgs in prop::collection::vec(arbitrary_message(), 1..60)) {
        let mut v = vehicle();
        v.load_plan(MissionType::Mission, StoredPlan::new(square())).expect("plan");
        let before = v.missions().plan(MissionType::Mission).clone();
        let mut t = Duration::ZERO;
        for m in &msgs {
            t += Duration::from_millis(37);
            v.handle_message(t, &GCS, m);
            let out = drain(&mut v);
            if let MavMessage::COMMAND_LONG(c) = m {
                prop_assert!(acks(&out).iter().any(|(cmd, _)| *cmd == c.command), "no ACK for {:?}", c.command);
            }
            let controls = v.step(t, &ready_input());
            prop_assert!(controls.iter().all(|c| (-1.0..=1.0).contains(c)), "{controls:?}");
            drain(&mut v);
        }
        let after = v.missions().plan(MissionType::Mission);
        prop_assert!(after == &before || missions::validate_plan(MissionType::Mission, &after.items).is_ok());
    }

    /// Random bytes through the framing never reach the vehicle as anything but whole frames.
    #[test]
    fn random_bytes_never_panic_the_decoder_or_vehicle(bytes in prop::collection::vec(any::<u8>(), 0..2048)) {
        let mut dec = link::frame::FrameDecoder::new();
        dec.push(&bytes);
        let mut v = vehicle();
        while let Some(f) = dec.next_frame() {
            if let Ok((h, m)) = f.decode() {
                v.handle_message(Duration::from_millis(1), &h, &m);
            }
            let _ = unsupported_command_ack(&f, 1, 1, 0);
        }
        v.step(Duration::from_millis(2), &ready_input());
    }
}
