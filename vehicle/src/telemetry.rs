//! Telemetry: the schedule (which message is due when; rates are per message id and can be
//! changed at run time, MAV_CMD_SET_MESSAGE_INTERVAL) and the messages the vehicle streams
//! (HEARTBEAT, SYS_STATUS, HOME_POSITION, MISSION_CURRENT, ...), built from its state.

use std::collections::BTreeMap;
use std::time::Duration;

use autopilot::Mode;
use mavlink::dialects::common::*;
use missions::MissionType;

use crate::gondola::Battery;
use crate::modes::VehicleMode;
use crate::{BatteryLevel, CameraHealth, StepInput, Vehicle, params};

/// Message ids the schedule knows about.
pub mod ids {
    /// HEARTBEAT.
    pub const HEARTBEAT: u32 = 0;
    /// SYS_STATUS.
    pub const SYS_STATUS: u32 = 1;
    /// ATTITUDE.
    pub const ATTITUDE: u32 = 30;
    /// LOCAL_POSITION_NED.
    pub const LOCAL_POSITION_NED: u32 = 32;
    /// GLOBAL_POSITION_INT.
    pub const GLOBAL_POSITION_INT: u32 = 33;
    /// MISSION_CURRENT.
    pub const MISSION_CURRENT: u32 = 42;
    /// DISTANCE_SENSOR.
    pub const DISTANCE_SENSOR: u32 = 132;
    /// BATTERY_STATUS.
    pub const BATTERY_STATUS: u32 = 147;
    /// AUTOPILOT_VERSION.
    pub const AUTOPILOT_VERSION: u32 = 148;
    /// EXTENDED_SYS_STATE.
    pub const EXTENDED_SYS_STATE: u32 = 245;
    /// HOME_POSITION.
    pub const HOME_POSITION: u32 = 242;
    /// GPS_GLOBAL_ORIGIN.
    pub const GPS_GLOBAL_ORIGIN: u32 = 49;
    /// AVAILABLE_MODES.
    pub const AVAILABLE_MODES: u32 = 435;
    /// CURRENT_MODE.
    pub const CURRENT_MODE: u32 = 436;
    /// NAMED_VALUE_FLOAT (`LOC_LAT_MS`: localization latency).
    pub const NAMED_VALUE_FLOAT: u32 = 251;
}

#[derive(Clone, Copy, Debug)]
struct Entry {
    default: Option<Duration>,
    /// As asked for (default or MAV_CMD_SET_MESSAGE_INTERVAL); produced at
    /// [`Entry::effective`].
    interval: Option<Duration>,
    next: Duration,
    /// The longest interval a request may set (HEARTBEAT: 1 s, and it cannot be turned off).
    slowest: Option<Duration>,
    /// The shortest interval it can be produced at (a request for more is granted this).
    fastest: Duration,
}

/// The shortest interval a message is streamed at unless [`Schedule::set_fastest`] says
/// otherwise: the control period (30 Hz). Telemetry is produced once per control step, so a
/// faster request is granted at this rate and MAV_CMD_GET_MESSAGE_INTERVAL says so. ATTITUDE
/// goes out with the gondola's IMU samples where there are any: its limit is their period.
pub const FASTEST_INTERVAL: Duration = Duration::from_nanos(33_333_333);

impl Entry {
    /// The interval it goes out at: as asked for, but no faster than it can be produced.
    fn effective(&self) -> Option<Duration> {
        self.interval.map(|i| i.max(self.fastest))
    }
}

/// Why MAV_CMD_SET_MESSAGE_INTERVAL was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
pub enum IntervalError {
    /// Not a message this vehicle streams.
    #[error("message {0} is not streamed")]
    Unknown(u32),
    /// HEARTBEAT cannot be turned off or slowed below 1 Hz.
    #[error("message {id} cannot be slower than {slowest_us} us")]
    TooSlow {
        /// The message.
        id: u32,
        /// The longest interval allowed, us.
        slowest_us: u64,
    },
    /// A negative interval other than -1.
    #[error("interval {0} us is not valid")]
    Invalid(i64),
}

/// Per-message intervals and due times.
#[derive(Clone, Debug)]
pub struct Schedule {
    entries: BTreeMap<u32, Entry>,
}

/// Pose-rate messages are not scheduled here: they go out with every pose update, capped by
/// their interval.
impl Schedule {
    /// The default rates: HEARTBEAT, SYS_STATUS, BATTERY_STATUS, MISSION_CURRENT,
    /// EXTENDED_SYS_STATE, NAMED_VALUE_FLOAT (where there is a value) 1 Hz; GLOBAL_POSITION_INT 10 Hz; DISTANCE_SENSOR 10 Hz; HOME_POSITION
    /// and GPS_GLOBAL_ORIGIN 0.2 Hz; LOCAL_POSITION_NED / ATTITUDE at the pose rate.
    pub fn new(pose_interval: Duration) -> Self {
        let mut entries = BTreeMap::new();
        let mut add = |id: u32, every: Option<Duration>| {
            entries.insert(
                id,
                Entry {
                    default: every,
                    interval: every,
                    next: Duration::ZERO,
                    slowest: (id == ids::HEARTBEAT).then_some(Duration::from_secs(1)),
                    fastest: FASTEST_INTERVAL,
                },
            );
        };
        let s = Duration::from_secs(1);
        add(ids::HEARTBEAT, Some(s));
        add(ids::SYS_STATUS, Some(s));
        add(ids::BATTERY_STATUS, Some(s));
        add(ids::MISSION_CURRENT, Some(s));
        add(ids::EXTENDED_SYS_STATE, Some(s));
        add(ids::CURRENT_MODE, Some(s));
        add(ids::NAMED_VALUE_FLOAT, Some(s));
        add(ids::GLOBAL_POSITION_INT, Some(Duration::from_millis(100)));
        add(ids::DISTANCE_SENSOR, Some(Duration::from_millis(100)));
        add(ids::HOME_POSITION, Some(Duration::from_secs(5)));
        add(ids::GPS_GLOBAL_ORIGIN, Some(Duration::from_secs(5)));
        add(ids::LOCAL_POSITION_NED, Some(pose_interval));
        add(ids::ATTITUDE, Some(pose_interval));
        Self { entries }
    }

    /// Is `id` due at `now`? If so, books its next slot.
    pub fn take_due(&mut self, id: u32, now: Duration) -> bool {
        let Some(e) = self.entries.get_mut(&id) else {
            return false;
        };
        let Some(interval) = e.effective() else {
            return false;
        };
        // A slightly early update (jitter of the caller's loop) still counts as on time; the
        // nominal phase is kept, so the tolerance never accumulates into a higher rate.
        let tolerance = if interval > Duration::from_millis(5) {
            Duration::from_millis(2)
        } else {
            Duration::ZERO
        };
        if now + tolerance < e.next {
            return false;
        }
        // After a long gap, restart the phase instead of bursting.
        e.next = if now > e.next + interval {
            now + interval
        } else {
            e.next + interval
        };
        true
    }

    /// The earliest due time of any scheduled message.
    pub fn next_due(&self) -> Option<Duration> {
        self.entries
            .values()
            .filter(|e| e.effective().is_some())
            .map(|e| e.next)
            .min()
    }

    /// Sets the shortest interval `id` can be produced at (ATTITUDE: the IMU's sample period
    /// once samples arrive, the control period again when they stop). The requested interval
    /// is kept; it goes out no faster than this, and GET_MESSAGE_INTERVAL says so.
    pub fn set_fastest(&mut self, id: u32, fastest: Duration) {
        if let Some(e) = self.entries.get_mut(&id) {
            e.fastest = fastest;
        }
    }

    /// The shortest interval `id` can be produced at now (`None` if unknown).
    pub fn fastest(&self, id: u32) -> Option<Duration> {
        self.entries.get(&id).map(|e| e.fastest)
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL: `interval_us` -1 disables, 0 restores the default,
    /// otherwise the interval in microseconds, raised to the message's fastest (see
    /// [`Schedule::set_fastest`]; [`FASTEST_INTERVAL`] unless set). Returns the
    /// interval granted (`None`: disabled). HEARTBEAT cannot be disabled or set slower than
    /// 1 s.
    pub fn set_interval(
        &mut self,
        id: u32,
        interval_us: i64,
        now: Duration,
    ) -> Result<Option<Duration>, IntervalError> {
        let e = self
            .entries
            .get_mut(&id)
            .ok_or(IntervalError::Unknown(id))?;
        let interval = match interval_us {
            -1 => None,
            0 => e.default,
            us if us > 0 => Some(Duration::from_micros(us as u64)),
            us => return Err(IntervalError::Invalid(us)),
        };
        if let Some(slowest) = e.slowest
            && interval.is_none_or(|i| i > slowest)
        {
            return Err(IntervalError::TooSlow {
                id,
                slowest_us: slowest.as_micros() as u64,
            });
        }
        e.interval = interval;
        e.next = now;
        Ok(e.effective())
    }

    /// The interval `id` goes out at (MAV_CMD_GET_MESSAGE_INTERVAL), `None` if
    /// disabled/unknown.
    pub fn interval(&self, id: u32) -> Option<Duration> {
        self.entries.get(&id).and_then(|e| e.effective())
    }

    /// Forces `id` to be sent at the next opportunity (on change, e.g. MISSION_CURRENT).
    pub fn trigger(&mut self, id: u32, now: Duration) {
        if let Some(e) = self.entries.get_mut(&id) {
            e.next = now;
        }
    }
}

impl Vehicle {
    pub(crate) fn telemetry(&mut self, now: Duration, input: &StepInput) {
        let t = self.time_boot_ms();
        let pose = input.pose;
        if self.schedule.take_due(ids::HEARTBEAT, now) {
            self.outbox.push_back(self.heartbeat());
        }
        if self.schedule.take_due(ids::LOCAL_POSITION_NED, now) {
            let [x, y, z] = pose.position_ned_m.map(|v| v as f32);
            let [vx, vy, vz] = pose.velocity_ned_mps.map(|v| v as f32);
            self.outbox
                .push_back(MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: t,
                    x,
                    y,
                    z,
                    vx,
                    vy,
                    vz,
                }));
        }
        if !self.imu_driven(now) && self.schedule.take_due(ids::ATTITUDE, now) {
            self.outbox.push_back(MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: t,
                roll: input.roll_rad as f32,
                pitch: input.pitch_rad as f32,
                yaw: pose.yaw_rad as f32,
                rollspeed: input.roll_rate_radps as f32,
                pitchspeed: input.pitch_rate_radps as f32,
                yawspeed: pose.yaw_rate_radps as f32,
            }));
        }
        if self.schedule.take_due(ids::GLOBAL_POSITION_INT, now) {
            let (lat, lon, alt) = self.config.origin.to_global(pose.position_ned_m);
            let hdg = (pose.yaw_rad.to_degrees().rem_euclid(360.0) * 100.0) as u16;
            let v = pose.velocity_ned_mps;
            self.outbox
                .push_back(MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                    time_boot_ms: t,
                    lat: (lat * 1e7).round() as i32,
                    lon: (lon * 1e7).round() as i32,
                    alt: (alt * 1000.0).round() as i32,
                    relative_alt: (pose.height_m() * 1000.0).round() as i32,
                    vx: (v[0] * 100.0).round() as i16,
                    vy: (v[1] * 100.0).round() as i16,
                    vz: (v[2] * 100.0).round() as i16,
                    hdg,
                }));
        }
        if self.schedule.take_due(ids::HOME_POSITION, now) || !self.home_sent {
            self.home_sent = true;
            self.outbox.push_back(self.home_position());
        }
        if self.schedule.take_due(ids::GPS_GLOBAL_ORIGIN, now) {
            self.outbox.push_back(self.gps_global_origin());
        }
        if self.schedule.take_due(ids::SYS_STATUS, now) {
            self.outbox.push_back(self.sys_status(input));
        }
        if self.schedule.take_due(ids::BATTERY_STATUS, now) {
            self.outbox.push_back(battery_status(&input.battery));
        }
        if self.schedule.take_due(ids::EXTENDED_SYS_STATE, now) {
            self.outbox.push_back(self.extended_sys_state());
        }
        if self.schedule.take_due(ids::CURRENT_MODE, now) {
            self.outbox.push_back(self.current_mode());
        }
        if self.schedule.take_due(ids::DISTANCE_SENSOR, now)
            && let Some(msg) = distance_sensor(t, input)
        {
            self.outbox.push_back(msg);
        }
        if let Some(ms) = input.localization_latency_ms
            && self.schedule.take_due(ids::NAMED_VALUE_FLOAT, now)
        {
            let mut name = [0u8; 10];
            name.copy_from_slice(b"LOC_LAT_MS");
            self.outbox
                .push_back(MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                    time_boot_ms: t,
                    value: ms,
                    name: name.into(),
                }));
        }
        let current = (
            self.autopilot
                .current_item()
                .unwrap_or(self.autopilot.mission_len() as u16),
            self.autopilot.mission_len() as u16,
        );
        if self.mission_current_sent != Some(current) {
            self.schedule.trigger(ids::MISSION_CURRENT, now);
        }
        if self.schedule.take_due(ids::MISSION_CURRENT, now) {
            self.mission_current_sent = Some(current);
            self.outbox.push_back(self.mission_current());
        }
    }

    pub(crate) fn heartbeat(&self) -> MavMessage {
        let armed = self.autopilot.armed();
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
        match self.mode() {
            VehicleMode::Manual => base |= MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
            VehicleMode::Auto(Mode::Guided) => base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED,
            VehicleMode::Auto(_) | VehicleMode::Takeoff => {
                base |= MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED
                    | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED
            }
        }
        if armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let system_status = if self.gcs_failsafe_active
            || self.localization_failsafe_active
            || self.gondola_silent
            || self.battery_level == BatteryLevel::Critical
        {
            MavState::MAV_STATE_CRITICAL
        } else if armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        };
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.mode().custom_mode(),
            mavtype: MavType::MAV_TYPE_AIRSHIP,
            autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
            base_mode: base,
            system_status,
            mavlink_version: 3,
        })
    }

    pub(crate) fn home_position(&self) -> MavMessage {
        let home = self.autopilot.home_ned_m();
        let (lat, lon, alt) = self.config.origin.to_global(home);
        MavMessage::HOME_POSITION(HOME_POSITION_DATA {
            latitude: (lat * 1e7).round() as i32,
            longitude: (lon * 1e7).round() as i32,
            altitude: (alt * 1000.0).round() as i32,
            x: home[0] as f32,
            y: home[1] as f32,
            z: home[2] as f32,
            q: [1.0, 0.0, 0.0, 0.0],
            approach_x: 0.0,
            approach_y: 0.0,
            approach_z: 0.0,
            time_usec: u64::from(self.time_boot_ms()) * 1000,
        })
    }

    pub(crate) fn gps_global_origin(&self) -> MavMessage {
        let o = self.config.origin;
        MavMessage::GPS_GLOBAL_ORIGIN(GPS_GLOBAL_ORIGIN_DATA {
            latitude: (o.lat_deg * 1e7).round() as i32,
            longitude: (o.lon_deg * 1e7).round() as i32,
            altitude: (o.alt_amsl_m * 1000.0).round() as i32,
            time_usec: u64::from(self.time_boot_ms()) * 1000,
        })
    }

    pub(crate) fn sys_status(&self, input: &StepInput) -> MavMessage {
        let present = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_LASER_POSITION
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_BATTERY
            | MavSysStatusSensor::MAV_SYS_STATUS_GEOFENCE
            | MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
        let mut health = present;
        // The geofence is always on (the room's walls and ceiling, GF_MAX_HGT, and the
        // uploaded fence if any); unhealthy while the uploaded fence is breached. Without the
        // bit MAVProxy reports a "fence breach" at connect.
        if self.fence_breached {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_GEOFENCE);
        }
        // What MAVSDK's `is_armable` and QGC's "Ready To Fly" read: healthy exactly when
        // arming would succeed.
        if self.arming_refusal().is_some() {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK);
        }
        if input.laser_range_m.is_none() {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_LASER_POSITION);
        }
        if !input.pose_valid || input.camera != CameraHealth::Ok {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION);
        }
        if !input.gondola_online {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS);
        }
        let b = input.battery;
        MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present: present,
            onboard_control_sensors_enabled: present,
            onboard_control_sensors_health: health,
            load: 0,
            voltage_battery: b.voltage_v.map_or(u16::MAX, |v| {
                (v * 1000.0).round().clamp(0.0, 65534.0) as u16
            }),
            current_battery: b
                .current_a
                .map_or(-1, |a| (a * 100.0).round().clamp(0.0, 32767.0) as i16),
            drop_rate_comm: 0,
            errors_comm: 0,
            errors_count1: 0,
            errors_count2: 0,
            errors_count3: 0,
            errors_count4: 0,
            battery_remaining: b.remaining_pct.map_or(-1, |p| p.min(100) as i8),
            onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
        })
    }

    pub(crate) fn extended_sys_state(&self) -> MavMessage {
        let landed_state = if !self.autopilot.armed() {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND
        } else if self.mode() == VehicleMode::Auto(Mode::Land) {
            MavLandedState::MAV_LANDED_STATE_LANDING
        } else if self.mode() == VehicleMode::Takeoff {
            MavLandedState::MAV_LANDED_STATE_TAKEOFF
        } else {
            MavLandedState::MAV_LANDED_STATE_IN_AIR
        };
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state,
        })
    }

    pub(crate) fn current_mode(&self) -> MavMessage {
        let m = self.mode();
        MavMessage::CURRENT_MODE(CURRENT_MODE_DATA {
            custom_mode: m.custom_mode(),
            standard_mode: standard_mode(m.standard_mode()),
            intended_custom_mode: m.custom_mode(),
        })
    }

    pub(crate) fn mission_current(&self) -> MavMessage {
        let total = self.autopilot.mission_len() as u16;
        let seq = self.autopilot.current_item().unwrap_or(total);
        let mission_state = if total == 0 {
            MissionState::MISSION_STATE_NO_MISSION
        } else if self.autopilot.current_item().is_none() {
            MissionState::MISSION_STATE_COMPLETE
        } else if self.mode() == VehicleMode::Auto(Mode::Auto) && self.autopilot.armed() {
            if self.autopilot.paused() {
                MissionState::MISSION_STATE_PAUSED
            } else {
                MissionState::MISSION_STATE_ACTIVE
            }
        } else {
            MissionState::MISSION_STATE_NOT_STARTED
        };
        MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
            seq,
            total,
            mission_state,
            mission_mode: u8::from(self.mode() == VehicleMode::Auto(Mode::Auto)),
            mission_id: self.missions.plan(MissionType::Mission).opaque_id,
            fence_id: self.missions.plan(MissionType::Fence).opaque_id,
            rally_points_id: self.missions.plan(MissionType::Rally).opaque_id,
        })
    }
}

pub(crate) fn param_value(p: &params::ParamValue) -> MavMessage {
    MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
        param_value: p.wire_value,
        param_count: params::count(),
        param_index: p.index,
        param_id: p.name.into(),
        param_type: p.param_type,
    })
}

pub(crate) fn standard_mode(n: u8) -> MavStandardMode {
    match n {
        1 => MavStandardMode::MAV_STANDARD_MODE_POSITION_HOLD,
        5 => MavStandardMode::MAV_STANDARD_MODE_SAFE_RECOVERY,
        6 => MavStandardMode::MAV_STANDARD_MODE_MISSION,
        7 => MavStandardMode::MAV_STANDARD_MODE_LAND,
        8 => MavStandardMode::MAV_STANDARD_MODE_TAKEOFF,
        _ => MavStandardMode::MAV_STANDARD_MODE_NON_STANDARD,
    }
}

pub(crate) fn battery_status(b: &Battery) -> MavMessage {
    let mut voltages = [u16::MAX; 10];
    if let Some(v) = b.voltage_v {
        voltages[0] = (v * 1000.0).round().clamp(0.0, 65534.0) as u16;
    }
    MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
        current_consumed: -1,
        energy_consumed: -1,
        temperature: i16::MAX,
        voltages,
        current_battery: b
            .current_a
            .map_or(-1, |a| (a * 100.0).round().clamp(0.0, 32767.0) as i16),
        id: 0,
        battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
        mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
        battery_remaining: b.remaining_pct.map_or(-1, |p| p.min(100) as i8),
        time_remaining: 0,
        charge_state: MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_OK,
        voltages_ext: [0; 4],
        mode: MavBatteryMode::MAV_BATTERY_MODE_UNKNOWN,
        fault_bitmask: MavBatteryFault::empty(),
    })
}

pub(crate) fn distance_sensor(time_boot_ms: u32, input: &StepInput) -> Option<MavMessage> {
    let (min_m, max_m) = input.laser_limits_m?;
    let current = input
        .laser_range_m
        .map_or(u16::MAX, |r| (r * 100.0).round().clamp(0.0, 65534.0) as u16);
    Some(MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
        time_boot_ms,
        min_distance: (min_m * 100.0).round() as u16,
        max_distance: (max_m * 100.0).round() as u16,
        current_distance: current,
        mavtype: MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
        id: 0,
        orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
        covariance: 0,
        horizontal_fov: 0.0,
        vertical_fov: 0.0,
        quaternion: [0.0; 4],
        signal_quality: if input.laser_range_m.is_some() {
            100
        } else {
            0
        },
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rates_are_kept_and_changeable() {
        let mut s = Schedule::new(Duration::from_millis(33));
        let mut sent = 0;
        for ms in (0..10_000).step_by(10) {
            if s.take_due(ids::HEARTBEAT, Duration::from_millis(ms)) {
                sent += 1;
            }
        }
        assert_eq!(sent, 10);
        assert!(
            s.set_interval(ids::HEARTBEAT, 200_000, Duration::from_secs(10))
                .is_ok()
        );
        let mut sent = 0;
        for ms in (10_000..11_000).step_by(10) {
            if s.take_due(ids::HEARTBEAT, Duration::from_millis(ms)) {
                sent += 1;
            }
        }
        assert_eq!(sent, 5);
        // HEARTBEAT can be neither turned off nor slowed below 1 Hz.
        assert!(matches!(
            s.set_interval(ids::HEARTBEAT, -1, Duration::from_secs(11)),
            Err(IntervalError::TooSlow { .. })
        ));
        assert!(
            s.set_interval(ids::HEARTBEAT, 5_000_000, Duration::from_secs(11))
                .is_err()
        );
        assert_eq!(s.interval(ids::HEARTBEAT), Some(Duration::from_millis(200)));
        // Others can; a faster rate than the control step is granted at the control rate.
        assert_eq!(
            s.set_interval(ids::SYS_STATUS, -1, Duration::ZERO),
            Ok(None)
        );
        assert!(!s.take_due(ids::SYS_STATUS, Duration::from_secs(20)));
        assert_eq!(
            s.set_interval(ids::ATTITUDE, 1_000, Duration::ZERO),
            Ok(Some(FASTEST_INTERVAL))
        );
        assert_eq!(
            s.set_interval(9999, 1000, Duration::ZERO),
            Err(IntervalError::Unknown(9999))
        );
    }

    #[test]
    fn a_faster_source_raises_the_limit_and_the_request_is_kept() {
        let mut s = Schedule::new(FASTEST_INTERVAL);
        let imu = Duration::from_millis(20);
        // 100 Hz asked before the IMU is heard: the control rate.
        assert_eq!(
            s.set_interval(ids::ATTITUDE, 10_000, Duration::ZERO),
            Ok(Some(FASTEST_INTERVAL))
        );
        s.set_fastest(ids::ATTITUDE, imu);
        assert_eq!(s.interval(ids::ATTITUDE), Some(imu));
        // The IMU goes quiet: back to the control rate, and the request returns with it.
        s.set_fastest(ids::ATTITUDE, FASTEST_INTERVAL);
        assert_eq!(s.interval(ids::ATTITUDE), Some(FASTEST_INTERVAL));
        s.set_fastest(ids::ATTITUDE, imu);
        assert_eq!(
            s.set_interval(ids::ATTITUDE, 25_000, Duration::ZERO),
            Ok(Some(Duration::from_millis(25)))
        );
        // Others keep the control-rate limit.
        assert_eq!(
            s.set_interval(ids::LOCAL_POSITION_NED, 20_000, Duration::ZERO),
            Ok(Some(FASTEST_INTERVAL))
        );
    }
}
