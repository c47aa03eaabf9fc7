//! The bridge's side of the gondola link (base station <-> gondola microcontroller), sans-IO.
//!
//! Gondola -> base: HEARTBEAT (1 Hz), DISTANCE_SENSOR from the downward laser, BATTERY_STATUS /
//! SYS_STATUS, optional SCALED_IMU. Base -> gondola: SET_ACTUATOR_CONTROL_TARGET with
//! `controls[0..4] = [left forward, right forward, vertical 1, vertical 2]` in [-1, 1]. The
//! gondola stops its motors when no command arrived for 0.5 s, so the bridge must keep sending
//! at the control rate.

use std::time::Duration;

use mavlink::MavHeader;
use mavlink::dialects::common::{
    MavMessage, MavSensorOrientation, SET_ACTUATOR_CONTROL_TARGET_DATA,
};

/// One laser reading.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LaserReading {
    /// Range along the beam, m.
    pub range_m: f64,
    /// When it arrived (bridge clock).
    pub received: Duration,
}

/// Battery as the gondola reports it.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Battery {
    /// Voltage, V.
    pub voltage_v: Option<f64>,
    /// Current drawn, A.
    pub current_a: Option<f64>,
    /// Remaining capacity, percent.
    pub remaining_pct: Option<u8>,
}

/// Gyro rates from SCALED_IMU, rad/s (body frame).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Gyro {
    /// Roll rate.
    pub p_radps: f64,
    /// Pitch rate.
    pub q_radps: f64,
    /// Yaw rate.
    pub r_radps: f64,
}

/// Settings of the gondola link.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GondolaLinkConfig {
    /// The gondola counts as silent after this long without any message, s.
    pub silence_timeout_s: f64,
    /// A laser reading older than this is stale, s.
    pub laser_timeout_s: f64,
    /// An IMU sample older than this is stale (for the estimator's yaw rate), s.
    pub imu_timeout_s: f64,
    /// Our component id on the gondola link (the autopilot).
    pub component_id: u8,
}

impl Default for GondolaLinkConfig {
    fn default() -> Self {
        Self {
            silence_timeout_s: 1.5,
            laser_timeout_s: 0.3,
            imu_timeout_s: 0.3,
            component_id: 1,
        }
    }
}

/// Tracks what the gondola reports and builds motor commands for it.
#[derive(Clone, Debug)]
pub struct GondolaClient {
    config: GondolaLinkConfig,
    gondola: Option<(u8, u8)>,
    last_message: Option<Duration>,
    last_heartbeat: Option<Duration>,
    laser: Option<LaserReading>,
    laser_limits_m: Option<(f64, f64)>,
    battery: Battery,
    gyro: Option<Gyro>,
    imu_received: Option<Duration>,
    specific_force_g: Option<[f64; 3]>,
    ignored: u64,
}

impl GondolaClient {
    /// A client that has heard nothing yet.
    pub fn new(config: GondolaLinkConfig) -> Self {
        Self {
            config,
            gondola: None,
            last_message: None,
            last_heartbeat: None,
            laser: None,
            laser_limits_m: None,
            battery: Battery::default(),
            gyro: None,
            imu_received: None,
            specific_force_g: None,
            ignored: 0,
        }
    }

    /// Takes one message from the gondola link.
    pub fn handle_message(&mut self, now: Duration, header: &MavHeader, msg: &MavMessage) {
        self.last_message = Some(now);
        let source = (header.system_id as u8, header.component_id);
        match msg {
            MavMessage::HEARTBEAT(_) => {
                self.gondola = Some(source);
                self.last_heartbeat = Some(now);
            }
            MavMessage::DISTANCE_SENSOR(d) => {
                if d.orientation != MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270 {
                    self.ignored += 1;
                    return;
                }
                let min_m = f64::from(d.min_distance) / 100.0;
                let max_m = f64::from(d.max_distance) / 100.0;
                self.laser_limits_m = Some((min_m, max_m));
                // UINT16_MAX means "unknown"; below the minimum range means the gondola is on
                // (or within a few cm of) the floor: height 0 as far as control is concerned.
                let range_m = f64::from(d.current_distance) / 100.0;
                if d.current_distance == u16::MAX || range_m > max_m {
                    return;
                }
                let range_m = if range_m < min_m { 0.0 } else { range_m };
                self.laser = Some(LaserReading {
                    range_m,
                    received: now,
                });
            }
            MavMessage::BATTERY_STATUS(b) => {
                let cells: Vec<u16> = b
                    .voltages
                    .iter()
                    .copied()
                    .filter(|v| *v != u16::MAX)
                    .collect();
                if !cells.is_empty() {
                    self.battery.voltage_v =
                        Some(cells.iter().map(|v| f64::from(*v)).sum::<f64>() / 1000.0);
                }
                self.battery.current_a =
                    (b.current_battery >= 0).then(|| f64::from(b.current_battery) / 100.0);
                self.battery.remaining_pct =
                    (b.battery_remaining >= 0).then_some(b.battery_remaining as u8);
            }
            MavMessage::SYS_STATUS(s) => {
                if s.voltage_battery != u16::MAX && self.battery.voltage_v.is_none() {
                    self.battery.voltage_v = Some(f64::from(s.voltage_battery) / 1000.0);
                }
                if s.battery_remaining >= 0 && self.battery.remaining_pct.is_none() {
                    self.battery.remaining_pct = Some(s.battery_remaining as u8);
                }
            }
            MavMessage::SCALED_IMU(imu) => {
                self.specific_force_g = Some([
                    f64::from(imu.xacc) / 1000.0,
                    f64::from(imu.yacc) / 1000.0,
                    f64::from(imu.zacc) / 1000.0,
                ]);
                self.gyro = Some(Gyro {
                    p_radps: f64::from(imu.xgyro) / 1000.0,
                    q_radps: f64::from(imu.ygyro) / 1000.0,
                    r_radps: f64::from(imu.zgyro) / 1000.0,
                });
                self.imu_received = Some(now);
            }
            _ => self.ignored += 1,
        }
    }

    /// The gondola has sent something recently.
    pub fn online(&self, now: Duration) -> bool {
        self.last_message
            .is_some_and(|t| now.saturating_sub(t).as_secs_f64() <= self.config.silence_timeout_s)
    }

    /// The last laser reading if it is fresh.
    pub fn laser(&self, now: Duration) -> Option<LaserReading> {
        self.laser
            .filter(|l| now.saturating_sub(l.received).as_secs_f64() <= self.config.laser_timeout_s)
    }

    /// The last laser reading, fresh or not.
    pub fn last_laser(&self) -> Option<LaserReading> {
        self.laser
    }

    /// Laser min/max range as the gondola reports it, m.
    pub fn laser_limits_m(&self) -> Option<(f64, f64)> {
        self.laser_limits_m
    }

    /// Battery state.
    pub fn battery(&self) -> Battery {
        self.battery
    }

    /// Gyro rates, if the gondola sends SCALED_IMU.
    pub fn gyro(&self) -> Option<Gyro> {
        self.gyro
    }

    /// The rate of the heading (the Euler yaw rate, `(q sin roll + r cos roll) / cos pitch`)
    /// from the last IMU sample if it is fresh, rad/s; `None` without a fresh sample or when
    /// the gondola is tilted past 60 degrees.
    pub fn heading_rate_radps(&self, now: Duration) -> Option<f64> {
        let fresh = self
            .imu_received
            .is_some_and(|t| now.saturating_sub(t).as_secs_f64() <= self.config.imu_timeout_s);
        let g = self.gyro.filter(|_| fresh)?;
        let (roll, pitch) = self.tilt_rad().unwrap_or((0.0, 0.0));
        (pitch.cos() >= 0.5)
            .then(|| (g.q_radps * roll.sin() + g.r_radps * roll.cos()) / pitch.cos())
    }

    /// Roll and pitch from the accelerometer's gravity direction, rad (exact at rest; the
    /// gondola's swing adds error of the order of its acceleration over g).
    pub fn tilt_rad(&self) -> Option<(f64, f64)> {
        let [fx, fy, fz] = self.specific_force_g?;
        if fx == 0.0 && fy == 0.0 && fz == 0.0 {
            return None;
        }
        Some(((-fy).atan2(-fz), fx.atan2(fy.hypot(fz))))
    }

    /// Height from the laser range, corrected for tilt where the accelerometer gives it, m.
    pub fn laser_height_m(&self, now: Duration) -> Option<f64> {
        let l = self.laser(now)?;
        let (roll, pitch) = self.tilt_rad().unwrap_or((0.0, 0.0));
        Some(l.range_m * roll.cos() * pitch.cos())
    }

    /// System and component id of the gondola, once it sent a heartbeat.
    pub fn gondola_id(&self) -> Option<(u8, u8)> {
        self.gondola
    }

    /// Messages that were not for us or not understood.
    pub fn ignored(&self) -> u64 {
        self.ignored
    }

    /// The motor command message for `controls` (clamped to [-1, 1]; NaN becomes 0).
    pub fn command(&self, now: Duration, controls: [f32; 4]) -> MavMessage {
        let (target_system, target_component) = self.gondola.unwrap_or((0, 0));
        let mut c = [0.0f32; 8];
        for (slot, v) in c.iter_mut().zip(controls) {
            *slot = if v.is_finite() {
                v.clamp(-1.0, 1.0)
            } else {
                0.0
            };
        }
        MavMessage::SET_ACTUATOR_CONTROL_TARGET(SET_ACTUATOR_CONTROL_TARGET_DATA {
            time_usec: now.as_micros() as u64,
            controls: c,
            group_mlx: 0,
            target_system,
            target_component,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::{DISTANCE_SENSOR_DATA, MavDistanceSensor};

    fn hdr() -> MavHeader {
        MavHeader {
            system_id: 1,
            component_id: 158,
            sequence: 0,
        }
    }

    fn laser_msg(cm: u16) -> MavMessage {
        MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
            time_boot_ms: 0,
            min_distance: 4,
            max_distance: 400,
            current_distance: cm,
            mavtype: MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
            id: 0,
            orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
            covariance: 0,
            horizontal_fov: 0.0,
            vertical_fov: 0.0,
            quaternion: [0.0; 4],
            signal_quality: 100,
        })
    }

    #[test]
    fn laser_readings_expire_and_unknown_is_not_a_reading() {
        let mut g = GondolaClient::new(GondolaLinkConfig::default());
        g.handle_message(Duration::from_secs(1), &hdr(), &laser_msg(180));
        assert_eq!(
            g.laser(Duration::from_millis(1100)).map(|l| l.range_m),
            Some(1.8)
        );
        assert_eq!(g.laser(Duration::from_secs(2)), None, "stale");
        g.handle_message(Duration::from_secs(3), &hdr(), &laser_msg(u16::MAX));
        assert_eq!(g.laser(Duration::from_secs(3)), None);
        // Below the minimum range: on the floor.
        g.handle_message(Duration::from_secs(4), &hdr(), &laser_msg(0));
        assert_eq!(
            g.laser(Duration::from_secs(4)).map(|l| l.range_m),
            Some(0.0)
        );
        assert!(g.online(Duration::from_secs(3)));
        assert!(!g.online(Duration::from_secs(10)));
    }

    #[test]
    fn commands_are_clamped_and_nan_safe() {
        let g = GondolaClient::new(GondolaLinkConfig::default());
        let MavMessage::SET_ACTUATOR_CONTROL_TARGET(m) =
            g.command(Duration::ZERO, [2.0, -3.0, f32::NAN, 0.5])
        else {
            panic!("wrong message");
        };
        assert_eq!(&m.controls[..4], &[1.0, -1.0, 0.0, 0.5]);
    }

    #[test]
    fn the_heading_rate_comes_from_a_fresh_imu_sample() {
        let imu = |zgyro: i16, yacc: i16, zacc: i16| {
            MavMessage::SCALED_IMU(mavlink::dialects::common::SCALED_IMU_DATA {
                zgyro,
                yacc,
                zacc,
                ..Default::default()
            })
        };
        let mut g = GondolaClient::new(GondolaLinkConfig::default());
        assert_eq!(g.heading_rate_radps(Duration::ZERO), None);
        // Level (1 g down): the body z rate is the heading rate.
        g.handle_message(Duration::from_secs(1), &hdr(), &imu(500, 0, -1000));
        let r = g
            .heading_rate_radps(Duration::from_millis(1100))
            .expect("fresh");
        assert!((r - 0.5).abs() < 1e-9, "{r}");
        assert_eq!(g.heading_rate_radps(Duration::from_secs(2)), None, "stale");
        // Rolled 30 degrees: r cos(roll) (q is 0).
        g.handle_message(Duration::from_secs(3), &hdr(), &imu(500, 500, -866));
        let r = g.heading_rate_radps(Duration::from_secs(3)).expect("fresh");
        assert!((r - 0.5 * 30f64.to_radians().cos()).abs() < 1e-3, "{r}");
    }
}
