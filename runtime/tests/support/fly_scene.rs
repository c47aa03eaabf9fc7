//! The scene both `blimp fly` tests fly in, on the wall clock (`tests/fly.rs` in the root
//! package) and on virtual time (`runtime/tests/fly_loop.rs`): the pose the camera frames are
//! taken from, the ground station's messages, the motion capture's, and what the ground station
//! listens for.

use std::net::UdpSocket;
use std::sync::atomic::{AtomicU16, Ordering};

use mavlink::MavHeader;
use mavlink::dialects::common::*;
use sim::render::Pose;

/// The ground station's header.
pub const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

/// The pose the camera frames are taken from (and the motion capture reports).
pub const POSE: Pose = Pose {
    position_ned_m: [0.4, -0.3, -1.5],
    yaw_rad: 0.5,
    roll_rad: 0.0,
    pitch_rad: 0.0,
};

/// The ground station's HEARTBEAT.
pub fn gcs_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        ..Default::default()
    })
}

/// ARM, addressed to the vehicle (system 1, component 1).
pub fn arm() -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        param1: 1.0,
        target_system: 1,
        target_component: 1,
        ..Default::default()
    })
}

/// The motion capture's ATT_POS_MOCAP of [`POSE`].
pub fn mocap() -> MavMessage {
    let (sin, cos) = (
        (POSE.yaw_rad / 2.0).sin() as f32,
        (POSE.yaw_rad / 2.0).cos() as f32,
    );
    MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA {
        q: [cos, 0.0, 0.0, sin],
        x: POSE.position_ned_m[0] as f32,
        y: POSE.position_ned_m[1] as f32,
        z: POSE.position_ned_m[2] as f32,
        ..Default::default()
    })
}

/// What the ground station heard.
#[derive(Default, Debug)]
pub struct Heard<T> {
    /// The answer to ARM, and a mark of when it came (`T`: whatever the test's clock is).
    pub arm_result: Option<(T, MavResult)>,
    /// Every STATUSTEXT, one per line.
    pub texts: String,
    /// Every LOCAL_POSITION_NED (x, y), m.
    pub local_positions: Vec<[f32; 2]>,
    /// Every frame-to-pose latency the vehicle published (LOC_LAT_MS), ms.
    pub latency_ms: Vec<f32>,
}

impl<T> Heard<T> {
    /// Takes note of `msg`, received at `at`.
    pub fn hear(&mut self, at: T, msg: MavMessage) {
        match msg {
            MavMessage::COMMAND_ACK(a) if a.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                self.arm_result = Some((at, a.result));
            }
            MavMessage::STATUSTEXT(s) => {
                let text = String::from_utf8_lossy(&s.text[..]);
                self.texts.push_str(text.trim_end_matches('\0'));
                self.texts.push('\n');
            }
            MavMessage::LOCAL_POSITION_NED(p) => self.local_positions.push([p.x, p.y]),
            MavMessage::NAMED_VALUE_FLOAT(v) if &v.name[..] == b"LOC_LAT_MS" => {
                self.latency_ms.push(v.value);
            }
            _ => {}
        }
    }
}

/// `N` distinct UDP ports on 127.0.0.1, free when asked for, for the bridge to bind (`udpin`)
/// some time later.
///
/// A port asked of the kernel and released (bind to port 0, drop) can be handed to any other
/// socket bound to port 0 before the bridge binds it, and in CI one was ("Address already in
/// use"). These ports lie below the kernel's ephemeral range
/// (`/proc/sys/net/ipv4/ip_local_port_range`, from 32768 by default), which is where every
/// socket bound to port 0 gets its port, and they are taken in turn from one counter, so no two
/// tests of this process are given the same port. The counter starts at an offset set by the
/// process id, so two test processes side by side start apart.
pub fn bridge_udp_ports<const N: usize>() -> [u16; N] {
    static NEXT: AtomicU16 = AtomicU16::new(0);
    let ephemeral_low: u16 = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(32768);
    let low = ephemeral_low.saturating_sub(10_000).max(1024);
    let span = ephemeral_low - low;
    let offset = (std::process::id() % u32::from(span)) as u16;
    std::array::from_fn(|_| {
        for _ in 0..span {
            let port = low + (offset + NEXT.fetch_add(1, Ordering::Relaxed) % span) % span;
            if UdpSocket::bind(("127.0.0.1", port)).is_ok() {
                return port;
            }
        }
        panic!("no free UDP port in {low}..{ephemeral_low}")
    })
}
