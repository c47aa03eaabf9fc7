//! Where ground stations rely on PX4's behaviour: TIMESYNC answered, SYS_STATUS's pre-arm bit
//! true exactly when arming would succeed, MISSION_CLEAR_ALL in flight holds where the blimp is.

mod support;

use std::time::Duration;
use support::{GCS, command, drain, ready_input};

use mavlink::dialects::common::*;
use missions::{MissionType, RawItem, StoredPlan};
use vehicle::params::Settings;
use vehicle::{StepInput, Vehicle, VehicleConfig};

#[test]
fn timesync_is_answered_with_our_clock_and_the_echo() {
    let mut v = Vehicle::new(VehicleConfig::default(), Settings::default());
    v.step(Duration::from_millis(1500), &ready_input());
    drain(&mut v);
    v.handle_message(
        Duration::from_millis(1500),
        &GCS,
        &MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: 123_456_789,
            ..Default::default()
        }),
    );
    let answer = drain(&mut v).into_iter().find_map(|m| match m {
        MavMessage::TIMESYNC(t) => Some(t),
        _ => None,
    });
    let t = answer.expect("TIMESYNC answered");
    assert_eq!(t.ts1, 123_456_789);
    assert_eq!(t.tc1, 1_500_000_000);
    // An answer (tc1 != 0) is not answered again.
    v.handle_message(
        Duration::from_millis(1600),
        &GCS,
        &MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 5,
            ts1: 1,
            ..Default::default()
        }),
    );
    assert!(
        !drain(&mut v)
            .iter()
            .any(|m| matches!(m, MavMessage::TIMESYNC(_)))
    );
}

fn prearm_healthy(v: &mut Vehicle, at_s: u64, input: &StepInput) -> bool {
    v.step(Duration::from_secs(at_s), input);
    let status = drain(v)
        .into_iter()
        .find_map(|m| match m {
            MavMessage::SYS_STATUS(s) => Some(s),
            _ => None,
        })
        .expect("SYS_STATUS at 1 Hz");
    let bit = MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
    assert!(status.onboard_control_sensors_present.contains(bit));
    assert!(status.onboard_control_sensors_enabled.contains(bit));
    status.onboard_control_sensors_health.contains(bit)
}

#[test]
fn the_prearm_bit_is_healthy_exactly_when_arming_would_succeed() {
    let mut v = Vehicle::new(VehicleConfig::default(), Settings::default());
    assert!(prearm_healthy(&mut v, 1, &ready_input()));
    let silent = StepInput {
        gondola_online: false,
        ..ready_input()
    };
    assert!(!prearm_healthy(&mut v, 2, &silent));
    // And arming says the same.
    v.handle_message(
        Duration::from_secs(2),
        &GCS,
        &command(
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
    );
    assert!(!v.autopilot().armed());
    assert!(prearm_healthy(&mut v, 3, &ready_input()));
}

#[test]
fn clearing_the_mission_in_flight_holds_where_the_blimp_is() {
    let mut v = Vehicle::new(VehicleConfig::default(), Settings::default());
    let items: Vec<RawItem> = [(1.0, 1.0), (-1.0, 1.0)]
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
            z: -1.5,
            mission_type: MissionType::Mission,
        })
        .collect();
    v.load_plan(MissionType::Mission, StoredPlan::new(items))
        .expect("plan");
    v.step(Duration::ZERO, &ready_input());
    v.arm_and_start().expect("start");
    // In the air, half-way.
    let mut flying = ready_input();
    flying.pose.position_ned_m = [0.5, 0.5, -1.5];
    v.step(Duration::from_secs(10), &flying);
    assert_eq!(v.mode().name(), "Mission");
    v.handle_message(
        Duration::from_secs(10),
        &GCS,
        &MavMessage::MISSION_CLEAR_ALL(MISSION_CLEAR_ALL_DATA {
            target_system: 1,
            target_component: 1,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        }),
    );
    v.step(Duration::from_secs(10) + Duration::from_millis(33), &flying);
    assert_eq!(v.mode().name(), "Hold");
    assert!(v.autopilot().armed());
    let target = v.last_output().target;
    let height = match target {
        Some(autopilot::Target::Station { position_ned_m, .. }) => -position_ned_m[2],
        other => panic!("station keeping expected, got {other:?}"),
    };
    assert!((height - 1.5).abs() < 1e-9, "holds at 1.5 m, not {height}");
}
