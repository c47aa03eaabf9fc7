//! The gondola microcontroller's settings ([`GondolaConfig`]: identity, telemetry rates,
//! command timeout) and what it counts ([`GondolaCounters`]); the microcontroller itself, with
//! the plant behind it, is [`crate::SimulatedBlimp`].

use serde::{Deserialize, Serialize};

/// Identity, telemetry rates and failsafe of the gondola microcontroller.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GondolaConfig {
    /// MAVLink system id of the gondola. Default 1 (same system as the vehicle).
    pub system_id: u8,
    /// MAVLink component id. Default 158 (`MAV_COMP_ID_PERIPHERAL`).
    pub component_id: u8,
    /// Motors stop when no valid command arrived for this long, s. Default 0.5.
    pub command_timeout_s: f64,
    /// `HEARTBEAT` rate, Hz. Default 1.
    pub heartbeat_hz: f64,
    /// `DISTANCE_SENSOR` rate (one laser sample each), Hz. Default 50.
    pub distance_sensor_hz: f64,
    /// `SYS_STATUS` and `BATTERY_STATUS` rate, Hz. Default 1.
    pub battery_hz: f64,
    /// Whether `SCALED_IMU` is sent. Default true.
    pub imu_enabled: bool,
    /// `SCALED_IMU` rate, Hz. Default 50.
    pub imu_hz: f64,
}

impl Default for GondolaConfig {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: 158,
            command_timeout_s: 0.5,
            heartbeat_hz: 1.0,
            distance_sensor_hz: 50.0,
            battery_hz: 1.0,
            imu_enabled: true,
            imu_hz: 50.0,
        }
    }
}

/// What the gondola did with the messages it was given.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GondolaCounters {
    /// Valid `SET_ACTUATOR_CONTROL_TARGET` commands applied.
    pub commands_accepted: u64,
    /// `SET_ACTUATOR_CONTROL_TARGET` for this gondola rejected (non-finite value, wrong group).
    pub commands_rejected: u64,
    /// Messages not understood or not addressed to this gondola.
    pub messages_ignored: u64,
    /// Outgoing messages dropped because nobody polled (the outbox holds [`OUTBOX_CAPACITY`]).
    pub messages_dropped: u64,
}

/// Outgoing messages kept before the oldest is dropped, like a full UART buffer.
pub const OUTBOX_CAPACITY: usize = 1024;
