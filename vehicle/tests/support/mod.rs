//! What the vehicle tests share: a ground station's header, a ready vehicle's input, draining
//! the outbox, a COMMAND_LONG.

use mavlink::MavHeader;
use mavlink::dialects::common::*;
use vehicle::{StepInput, Vehicle};

/// The ground station's header (sysid 255, compid 190).
pub const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

/// Sensors up, on the floor at the origin: arming would succeed.
pub fn ready_input() -> StepInput {
    StepInput {
        pose: autopilot::PoseEstimate::default(),
        pose_valid: true,
        laser_range_m: Some(0.0),
        laser_limits_m: Some((0.04, 4.0)),
        gondola_online: true,
        ..Default::default()
    }
}

/// Everything the vehicle has queued.
pub fn drain(v: &mut Vehicle) -> Vec<MavMessage> {
    std::iter::from_fn(|| v.poll_transmit()).collect()
}

/// A COMMAND_LONG to the vehicle (1/1), no confirmation.
pub fn command(cmd: MavCmd, p: [f32; 7]) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command: cmd,
        target_system: 1,
        target_component: 1,
        confirmation: 0,
    })
}
