//! What the SITL integration tests share: a ground station's header and the messages it
//! hands the vehicle directly (no link in between).

use mavlink::MavHeader;
use mavlink::dialects::common::{COMMAND_LONG_DATA, MavCmd, MavMessage};
use runtime::sitl::Sitl;

/// The ground station (system 255, component 190).
pub const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

/// `msg` from the ground station, handled at the simulation's time.
pub fn send(s: &mut Sitl, msg: &MavMessage) {
    let now = s.now();
    s.vehicle_mut().handle_message(now, &GCS, msg);
}

/// COMMAND_LONG `cmd` with params 1-7, to system 1, component 1.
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
