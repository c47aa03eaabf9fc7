//! What the mirror derives from the MAVLink stream for people: the pose and the last known
//! status of one vehicle. Sans-IO: fed messages, asked for JSON.

use mavlink::dialects::common::{MavMessage, MavModeFlag, MavSysStatusSensor};
use serde::{Deserialize, Serialize};

use vehicle::modes::{ModeRequest, from_custom_mode};

/// `blimp/{sysid}/pose`: the vehicle's pose estimate, in the room frame (local NED, metres,
/// radians), published once per LOCAL_POSITION_NED.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseSample {
    /// Vehicle system id.
    pub system_id: u8,
    /// North, m.
    pub x: f32,
    /// East, m.
    pub y: f32,
    /// Down, m (height = -z).
    pub z: f32,
    /// Heading, rad (NED, from ATTITUDE; 0 before the first one).
    pub yaw: f32,
    /// Velocity north, m/s.
    pub vx: f32,
    /// Velocity east, m/s.
    pub vy: f32,
    /// Velocity down, m/s.
    pub vz: f32,
    /// Yaw rate, rad/s.
    pub yaw_rate: f32,
    /// Where the fixes come from (`truth` in simulation, `cnn` with the camera).
    pub source: String,
    /// 1 while the localization is healthy (SYS_STATUS vision-position health bit), 0 when
    /// not, absent before the first SYS_STATUS.
    pub quality: Option<f32>,
    /// Vehicle boot time of the estimate, ms.
    pub time_boot_ms: u32,
    /// Wall-clock time of publication, s since the Unix epoch.
    pub timestamp: f64,
}

/// Mission progress from MISSION_CURRENT.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MissionProgress {
    /// Current item (equal to `total` when done or empty).
    pub seq: u16,
    /// Number of items.
    pub total: u16,
    /// MISSION_STATE name, e.g. `MISSION_STATE_ACTIVE`.
    pub state: String,
}

/// Battery, from BATTERY_STATUS (or SYS_STATUS before the first one).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct BatteryStatus {
    /// Voltage, V.
    pub voltage_v: Option<f32>,
    /// Current, A.
    pub current_a: Option<f32>,
    /// Remaining, percent.
    pub remaining_pct: Option<i8>,
}

/// Localization health, from SYS_STATUS.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LocalizationHealth {
    /// The vision-position sensor is reported healthy.
    pub healthy: bool,
    /// The downward laser is reported healthy.
    pub laser_healthy: bool,
}

/// `blimp/{sysid}/status` reply: the last known values (`null` where nothing arrived yet).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct VehicleStatus {
    /// Vehicle system id.
    pub system_id: u8,
    /// Mode name (`Hold`, `Mission`, `Manual`, ...), from HEARTBEAT custom_mode (PX4 layout).
    pub mode: Option<String>,
    /// HEARTBEAT custom_mode word.
    pub custom_mode: Option<u32>,
    /// Armed (HEARTBEAT base_mode safety flag).
    pub armed: Option<bool>,
    /// HEARTBEAT system_status name, e.g. `MAV_STATE_ACTIVE`.
    pub system_status: Option<String>,
    /// Mission progress.
    pub mission: Option<MissionProgress>,
    /// Battery voltage and charge, from the gondola (none before its first report).
    pub battery: Option<BatteryStatus>,
    /// Localization health.
    pub localization: Option<LocalizationHealth>,
    /// Messages the mirror published.
    pub published: u64,
    /// Messages the mirror dropped (queue overflow).
    pub dropped: u64,
    /// Wall-clock time of the last message, s since the Unix epoch.
    pub updated: Option<f64>,
}

/// Folds the vehicle's messages into [`VehicleStatus`] and [`PoseSample`]s.
#[derive(Clone, Debug)]
pub struct StatusTracker {
    status: VehicleStatus,
    source: String,
    yaw: f32,
    yaw_rate: f32,
}

impl StatusTracker {
    /// A tracker for vehicle `system_id`, whose fixes come from `source`.
    pub fn new(system_id: u8, source: &str) -> Self {
        Self {
            status: VehicleStatus {
                system_id,
                ..VehicleStatus::default()
            },
            source: source.to_string(),
            yaw: 0.0,
            yaw_rate: 0.0,
        }
    }

    /// Sets the pose source label.
    pub fn set_source(&mut self, source: &str) {
        source.clone_into(&mut self.source);
    }

    /// The last known status.
    pub fn status(&self) -> &VehicleStatus {
        &self.status
    }

    /// Sets the mirror's counters in the status.
    pub fn set_counters(&mut self, published: u64, dropped: u64) {
        self.status.published = published;
        self.status.dropped = dropped;
    }

    /// Takes one message the vehicle sent at `unix_s`; returns a pose sample when it was a
    /// LOCAL_POSITION_NED.
    pub fn update(&mut self, msg: &MavMessage, unix_s: f64) -> Option<PoseSample> {
        self.status.updated = Some(unix_s);
        match msg {
            MavMessage::HEARTBEAT(hb) => {
                self.status.custom_mode = Some(hb.custom_mode);
                self.status.mode = Some(mode_name(hb.custom_mode));
                self.status.armed = Some(
                    hb.base_mode
                        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
                );
                self.status.system_status = Some(format!("{:?}", hb.system_status));
            }
            MavMessage::SYS_STATUS(s) => {
                let h = s.onboard_control_sensors_health;
                self.status.localization = Some(LocalizationHealth {
                    healthy: h.contains(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION),
                    laser_healthy: h
                        .contains(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_LASER_POSITION),
                });
                let b = self
                    .status
                    .battery
                    .get_or_insert_with(BatteryStatus::default);
                b.voltage_v =
                    (s.voltage_battery != u16::MAX).then(|| f32::from(s.voltage_battery) / 1000.0);
                b.current_a =
                    (s.current_battery >= 0).then(|| f32::from(s.current_battery) / 100.0);
                b.remaining_pct = (s.battery_remaining >= 0).then_some(s.battery_remaining);
            }
            MavMessage::BATTERY_STATUS(s) => {
                self.status.battery = Some(BatteryStatus {
                    voltage_v: (s.voltages[0] != u16::MAX)
                        .then(|| f32::from(s.voltages[0]) / 1000.0),
                    current_a: (s.current_battery >= 0)
                        .then(|| f32::from(s.current_battery) / 100.0),
                    remaining_pct: (s.battery_remaining >= 0).then_some(s.battery_remaining),
                });
            }
            MavMessage::MISSION_CURRENT(m) => {
                self.status.mission = Some(MissionProgress {
                    seq: m.seq,
                    total: m.total,
                    state: format!("{:?}", m.mission_state),
                });
            }
            MavMessage::ATTITUDE(a) => {
                self.yaw = a.yaw;
                self.yaw_rate = a.yawspeed;
            }
            MavMessage::LOCAL_POSITION_NED(p) => {
                return Some(PoseSample {
                    system_id: self.status.system_id,
                    x: p.x,
                    y: p.y,
                    z: p.z,
                    yaw: self.yaw,
                    vx: p.vx,
                    vy: p.vy,
                    vz: p.vz,
                    yaw_rate: self.yaw_rate,
                    source: self.source.clone(),
                    quality: self
                        .status
                        .localization
                        .as_ref()
                        .map(|l| if l.healthy { 1.0 } else { 0.0 }),
                    time_boot_ms: p.time_boot_ms,
                    timestamp: unix_s,
                });
            }
            _ => {}
        }
        None
    }
}

/// The name of a PX4-layout custom_mode word (`0x...` when it is not one of ours).
pub fn mode_name(custom_mode: u32) -> String {
    match from_custom_mode(custom_mode) {
        Some(ModeRequest::Mode(m)) => m.name().to_string(),
        Some(ModeRequest::Takeoff) => "Takeoff".to_string(),
        None => format!("{custom_mode:#010x}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::*;
    use vehicle::modes::VehicleMode;

    #[test]
    fn heartbeat_gives_mode_and_armed() {
        let mut t = StatusTracker::new(3, "truth");
        let hb = HEARTBEAT_DATA {
            custom_mode: VehicleMode::Auto(autopilot::Mode::Auto).custom_mode(),
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            ..HEARTBEAT_DATA::default()
        };
        assert!(t.update(&MavMessage::HEARTBEAT(hb), 1.0).is_none());
        let s = t.status();
        assert_eq!(s.mode.as_deref(), Some("Mission"));
        assert_eq!(s.armed, Some(true));
        assert_eq!(s.system_status.as_deref(), Some("MAV_STATE_ACTIVE"));
        assert_eq!(mode_name(0xdead), "0x0000dead");
    }

    #[test]
    fn pose_combines_position_attitude_and_health() {
        let mut t = StatusTracker::new(1, "cnn");
        t.update(
            &MavMessage::ATTITUDE(ATTITUDE_DATA {
                yaw: 0.5,
                yawspeed: 0.1,
                ..ATTITUDE_DATA::default()
            }),
            1.0,
        );
        let pose = t
            .update(
                &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    x: 1.0,
                    y: -1.0,
                    z: -1.8,
                    time_boot_ms: 42,
                    ..LOCAL_POSITION_NED_DATA::default()
                }),
                2.0,
            )
            .expect("a pose");
        assert_eq!((pose.x, pose.y, pose.z, pose.yaw), (1.0, -1.0, -1.8, 0.5));
        assert_eq!(pose.source, "cnn");
        assert_eq!(pose.quality, None);
        t.update(
            &MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                onboard_control_sensors_health:
                    MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION,
                voltage_battery: 3700,
                current_battery: -1,
                battery_remaining: 80,
                ..SYS_STATUS_DATA::default()
            }),
            3.0,
        );
        let s = t.status();
        assert_eq!(s.localization.as_ref().map(|l| l.healthy), Some(true));
        let b = s.battery.clone().expect("battery");
        assert_eq!(
            (b.voltage_v, b.current_a, b.remaining_pct),
            (Some(3.7), None, Some(80))
        );
    }

    #[test]
    fn mission_current_gives_progress() {
        let mut t = StatusTracker::new(1, "truth");
        t.update(
            &MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
                seq: 2,
                total: 5,
                mission_state: MissionState::MISSION_STATE_ACTIVE,
                ..MISSION_CURRENT_DATA::default()
            }),
            1.0,
        );
        let m = t.status().mission.clone().expect("mission");
        assert_eq!(
            (m.seq, m.total, m.state.as_str()),
            (2, 5, "MISSION_STATE_ACTIVE")
        );
    }
}
