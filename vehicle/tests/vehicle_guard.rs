//! The vehicle against a hostile or careless ground station, on a virtual clock: answers held
//! until the state directory has them, the parameter list streamed (not multiplied), HEARTBEAT
//! that cannot be silenced, and one validator for every target.

mod support;

use std::time::Duration;
use support::{GCS, command, drain, ready_input};

use mavlink::dialects::common::*;
use missions::{MissionType, RawItem, StoredPlan};
use vehicle::params::Settings;
use vehicle::{PersistRequest, Vehicle, VehicleConfig, VehicleEvent};

fn vehicle() -> Vehicle {
    let mut v = Vehicle::new(VehicleConfig::default(), Settings::default());
    v.step(Duration::ZERO, &ready_input());
    drain(&mut v);
    while v.poll_event().is_some() {}
    v
}

fn persist_tokens(v: &mut Vehicle) -> Vec<(u64, PersistRequest)> {
    std::iter::from_fn(|| v.poll_event())
        .filter_map(|e| match e {
            VehicleEvent::Persist { token, request } => Some((token, request)),
            _ => None,
        })
        .collect()
}

fn ack_of(out: &[MavMessage], cmd: MavCmd) -> Option<MavResult> {
    out.iter().find_map(|m| match m {
        MavMessage::COMMAND_ACK(a) if a.command == cmd => Some(a.result),
        _ => None,
    })
}

fn texts(out: &[MavMessage]) -> String {
    // Chunks of one long text (chunk_seq > 0) join without a separator.
    let mut all = String::new();
    for m in out {
        if let MavMessage::STATUSTEXT(t) = m {
            if t.chunk_seq == 0 && !all.is_empty() {
                all.push_str(" | ");
            }
            all.push_str(String::from_utf8_lossy(&t.text[..]).trim_end_matches('\0'));
        }
    }
    all
}

fn param_set(name: &str, value: f32) -> MavMessage {
    MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: value,
        target_system: 1,
        target_component: 1,
        param_id: name.into(),
        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
    })
}

fn param_values(out: &[MavMessage]) -> Vec<(String, f32)> {
    out.iter()
        .filter_map(|m| match m {
            MavMessage::PARAM_VALUE(p) => Some((
                p.param_id
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string(),
                p.param_value,
            )),
            _ => None,
        })
        .collect()
}

fn waypoint(seq: u16, n: f64, e: f64, h: f32) -> RawItem {
    RawItem {
        seq,
        frame: 1,
        command: 16,
        current: seq == 0,
        autocontinue: true,
        params: [0.0, 0.25, 0.0, f32::NAN],
        x: (n * 1e4) as i32,
        y: (e * 1e4) as i32,
        z: -h,
        mission_type: MissionType::Mission,
    }
}

/// Uploads `items` (MISSION_COUNT, then each item as asked) and returns everything sent.
fn upload(v: &mut Vehicle, now: Duration, items: &[RawItem]) -> Vec<MavMessage> {
    let mt = items
        .first()
        .map_or(MavMissionType::MAV_MISSION_TYPE_MISSION, |i| {
            i.mission_type.to_mav()
        });
    v.handle_message(
        now,
        &GCS,
        &MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
            count: items.len() as u16,
            target_system: 1,
            target_component: 1,
            mission_type: mt,
            opaque_id: 0,
        }),
    );
    let mut out = drain(v);
    for it in items {
        v.handle_message(
            now,
            &GCS,
            &MavMessage::MISSION_ITEM_INT(it.to_item_int(1, 1)),
        );
        out.extend(drain(v));
    }
    out
}

fn mission_ack(out: &[MavMessage]) -> Option<MavMissionResult> {
    out.iter().rev().find_map(|m| match m {
        MavMessage::MISSION_ACK(a) => Some(a.mavtype),
        _ => None,
    })
}

#[test]
fn param_value_waits_for_the_disk_and_a_failed_write_keeps_the_stored_value() {
    let mut v = vehicle();
    let before = v.settings().autopilot.distance.kp as f32;
    v.handle_message(Duration::ZERO, &GCS, &param_set("DIST_KP", 0.9));
    assert!(
        param_values(&drain(&mut v)).is_empty(),
        "no PARAM_VALUE before the write"
    );
    let tokens = persist_tokens(&mut v);
    let [(token, PersistRequest::Params(values))] = &tokens[..] else {
        panic!("one params write: {tokens:?}")
    };
    assert!((values["DIST_KP"] - 0.9).abs() < 1e-6);
    v.persisted(*token, Ok(()));
    assert_eq!(param_values(&drain(&mut v)), vec![("DIST_KP".into(), 0.9)]);

    // A failed write: back to what is on disk, answered with it.
    v.handle_message(Duration::ZERO, &GCS, &param_set("DIST_KP", 0.1));
    let (token, _) = persist_tokens(&mut v).remove(0);
    v.persisted(token, Err("disk full".into()));
    let out = drain(&mut v);
    assert_eq!(param_values(&out), vec![("DIST_KP".into(), 0.9)]);
    assert!(texts(&out).contains("disk full"), "{}", texts(&out));
    assert!((v.settings().autopilot.distance.kp - 0.9).abs() < 1e-6);
    assert_ne!(before, 0.9);
}

#[test]
fn mission_ack_waits_for_the_disk_and_a_failed_write_keeps_the_stored_plan() {
    let mut v = vehicle();
    let first = [waypoint(0, 1.0, 1.0, 1.8), waypoint(1, -1.0, 1.0, 1.8)];
    let out = upload(&mut v, Duration::ZERO, &first);
    assert_eq!(mission_ack(&out), None, "no MISSION_ACK before the write");
    let (token, req) = persist_tokens(&mut v).remove(0);
    assert!(
        matches!(req, PersistRequest::Plan { mission_type: MissionType::Mission, ref plan } if plan.items.len() == 2)
    );
    v.persisted(token, Ok(()));
    assert_eq!(
        mission_ack(&drain(&mut v)),
        Some(MavMissionResult::MAV_MISSION_ACCEPTED)
    );

    let second = [waypoint(0, 0.5, 0.5, 1.0)];
    upload(&mut v, Duration::from_secs(1), &second);
    let (token, _) = persist_tokens(&mut v).remove(0);
    v.persisted(token, Err("read-only file system".into()));
    assert_eq!(
        mission_ack(&drain(&mut v)),
        Some(MavMissionResult::MAV_MISSION_ERROR)
    );
    assert_eq!(v.missions().plan(MissionType::Mission).items.len(), 2);
    assert_eq!(v.autopilot().mission_len(), 2);
}

#[test]
fn parameter_list_requests_restart_one_paced_stream() {
    let mut v = vehicle();
    let n = usize::from(vehicle::params::count());
    // 2,000 requests in one burst (one 56 kB datagram's worth).
    for _ in 0..2000 {
        v.handle_message(
            Duration::ZERO,
            &GCS,
            &MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
            }),
        );
    }
    let mut sent = param_values(&drain(&mut v)).len();
    let mut most_per_call = 0;
    for ms in 0..1000u64 {
        v.handle_timeout(Duration::from_millis(ms));
        let k = param_values(&drain(&mut v)).len();
        most_per_call = most_per_call.max(k);
        sent += k;
    }
    assert_eq!(sent, n, "the list once, not 2,000 times");
    assert!(most_per_call <= vehicle::PARAM_STREAM_BURST);
}

#[test]
fn heartbeat_cannot_be_silenced_or_slowed() {
    let mut v = vehicle();
    for us in [-1.0, 5_000_000.0] {
        v.handle_message(
            Duration::ZERO,
            &GCS,
            &command(
                MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                [0.0, us, 0.0, 0.0, 0.0, 0.0, 0.0],
            ),
        );
        assert_eq!(
            ack_of(&drain(&mut v), MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL),
            Some(MavResult::MAV_RESULT_DENIED)
        );
    }
    let mut beats = 0;
    for i in 1..=90u64 {
        v.step(Duration::from_millis(i * 1000 / 30), &ready_input());
        beats += drain(&mut v)
            .iter()
            .filter(|m| matches!(m, MavMessage::HEARTBEAT(_)))
            .count();
    }
    assert!((3..=4).contains(&beats), "3 s at 1 Hz: {beats}");
}

fn armed_vehicle() -> Vehicle {
    let mut v = vehicle();
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    );
    drain(&mut v);
    v
}

#[test]
fn every_target_path_checks_the_room_and_the_limits() {
    let mut v = armed_vehicle();
    // COMMAND_INT DO_REPOSITION in the local frame (x, y in m x 1e4), to the ceiling.
    for (frame, z) in [
        (MavFrame::MAV_FRAME_LOCAL_NED, -2.9f32),
        (MavFrame::MAV_FRAME_LOCAL_NED, -1e6),
    ] {
        v.handle_message(
            Duration::ZERO,
            &GCS,
            &MavMessage::COMMAND_INT(COMMAND_INT_DATA {
                param1: -1.0,
                param2: 0.0,
                param3: 0.0,
                param4: f32::NAN,
                x: 0,
                y: 0,
                z,
                command: MavCmd::MAV_CMD_DO_REPOSITION,
                target_system: 1,
                target_component: 1,
                frame,
                current: 0,
                autocontinue: 0,
            }),
        );
        let out = drain(&mut v);
        assert_eq!(
            ack_of(&out, MavCmd::MAV_CMD_DO_REPOSITION),
            Some(MavResult::MAV_RESULT_DENIED),
            "z {z}: {}",
            texts(&out)
        );
    }
    // DO_REPOSITION with an absurd speed.
    let (lat, lon, _) = v.config().origin.to_global([0.5, 0.5, 0.0]);
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_DO_REPOSITION,
            [100.0, 0.0, 0.0, f32::NAN, lat as f32, lon as f32, 1.0],
        ),
    );
    assert_eq!(
        ack_of(&drain(&mut v), MavCmd::MAV_CMD_DO_REPOSITION),
        Some(MavResult::MAV_RESULT_DENIED)
    );
    // SET_POSITION_TARGET_LOCAL_NED far above the room: ignored, with the reason.
    let before = v.mode();
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: 0,
            x: 0.0,
            y: 0.0,
            z: -1e6,
            vx: 0.0,
            vy: 0.0,
            vz: 0.0,
            afx: 0.0,
            afy: 0.0,
            afz: 0.0,
            yaw: 0.0,
            yaw_rate: 0.0,
            type_mask: PositionTargetTypemask::empty(),
            target_system: 1,
            target_component: 1,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        }),
    );
    let out = drain(&mut v);
    assert!(texts(&out).contains("above the limit"), "{}", texts(&out));
    assert_eq!(v.mode(), before);
    // Takeoff to 5 m.
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_NAV_TAKEOFF,
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0],
        ),
    );
    assert_eq!(
        ack_of(&drain(&mut v), MavCmd::MAV_CMD_NAV_TAKEOFF),
        Some(MavResult::MAV_RESULT_DENIED)
    );
    // DO_CHANGE_SPEED above the limit.
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_DO_CHANGE_SPEED,
            [1.0, 1.5, -1.0, 0.0, 0.0, 0.0, 0.0],
        ),
    );
    assert_eq!(
        ack_of(&drain(&mut v), MavCmd::MAV_CMD_DO_CHANGE_SPEED),
        Some(MavResult::MAV_RESULT_DENIED)
    );
}

#[test]
fn a_mission_outside_the_room_or_the_fence_is_refused_at_upload_and_at_start() {
    let mut v = vehicle();
    // A waypoint through the north wall.
    let out = upload(
        &mut v,
        Duration::ZERO,
        &[waypoint(0, 1.0, 1.0, 1.8), waypoint(1, 4.0, 0.0, 1.8)],
    );
    assert_eq!(
        mission_ack(&out),
        Some(MavMissionResult::MAV_MISSION_DENIED)
    );
    assert!(texts(&out).contains("item 1"), "{}", texts(&out));
    assert!(persist_tokens(&mut v).is_empty(), "nothing stored");
    assert_eq!(v.missions().plan(MissionType::Mission).items.len(), 0);

    // A mission inside the room, then a fence that leaves its second waypoint outside.
    upload(
        &mut v,
        Duration::ZERO,
        &[waypoint(0, 0.5, 0.5, 1.5), waypoint(1, 2.0, 0.0, 1.5)],
    );
    for (t, _) in persist_tokens(&mut v) {
        v.persisted(t, Ok(()));
    }
    let fence: Vec<RawItem> = [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
        .iter()
        .enumerate()
        .map(|(i, (n, e))| RawItem {
            seq: i as u16,
            frame: 1,
            command: 5001,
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
    drain(&mut v);
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    );
    v.handle_message(
        Duration::ZERO,
        &GCS,
        &command(MavCmd::MAV_CMD_MISSION_START, [0.0; 7]),
    );
    let out = drain(&mut v);
    assert_eq!(
        ack_of(&out, MavCmd::MAV_CMD_MISSION_START),
        Some(MavResult::MAV_RESULT_DENIED),
        "{}",
        texts(&out)
    );
    assert!(texts(&out).contains("geofence"), "{}", texts(&out));
    // The same mission uploaded now is refused at upload.
    let out = upload(
        &mut v,
        Duration::from_secs(1),
        &[waypoint(0, 0.5, 0.5, 1.5), waypoint(1, 2.0, 0.0, 1.5)],
    );
    assert_eq!(
        mission_ack(&out),
        Some(MavMissionResult::MAV_MISSION_DENIED)
    );
}
