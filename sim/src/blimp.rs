//! The simulated blimp ([`SimulatedBlimp`]): the gondola microcontroller emulator speaking the
//! gondola protocol of DESIGN.md (MAVLink 2, common dialect) on top of a simulated plant, laser
//! and battery, as a sans-IO state machine. The microcontroller's settings and counters are in
//! [`crate::gondola`].
//!
//! Gondola -> base:
//! - `HEARTBEAT` (default 1 Hz): `MAV_TYPE_ONBOARD_CONTROLLER`, `MAV_AUTOPILOT_INVALID` (the
//!   gondola is a peripheral, not an autopilot), base mode 0, `MAV_STATE_ACTIVE`.
//! - `DISTANCE_SENSOR` (default 50 Hz): the downward laser, `MAV_DISTANCE_SENSOR_LASER`,
//!   `MAV_SENSOR_ROTATION_PITCH_270`, distances in cm; a lost or out-of-range sample is sent as
//!   `current_distance = UINT16_MAX` (unknown) with `signal_quality = 1` (invalid), a good one
//!   with `signal_quality = 100`.
//! - `SYS_STATUS` and `BATTERY_STATUS` (default 1 Hz): voltage in mV, current in cA, remaining %.
//! - `SCALED_IMU` (default 50 Hz, optional): body rates in mrad/s and specific force in mG,
//!   noise-free, from the plant.
//!
//! Base -> gondola: `SET_ACTUATOR_CONTROL_TARGET`, group 0, addressed to this system and
//! component (or broadcast 0), `controls[0..4] = [left forward, right forward, vertical 1,
//! vertical 2]` in [-1, 1] (clamped). A command with a non-finite value in `controls[0..4]` or
//! another group is rejected and changes nothing. All motors stop when no valid command arrived
//! for `command_timeout_s`. Every other message is ignored (and counted).

use std::collections::VecDeque;
use std::time::Duration;

use mavlink::MavHeader;
use mavlink::dialects::common::{
    BATTERY_STATUS_DATA, DISTANCE_SENSOR_DATA, HEARTBEAT_DATA, MavAutopilot, MavBatteryChargeState,
    MavBatteryFault, MavBatteryFunction, MavBatteryMode, MavBatteryType, MavDistanceSensor,
    MavMessage, MavModeFlag, MavSensorOrientation, MavState, MavSysStatusSensor,
    MavSysStatusSensorExtended, MavType, SCALED_IMU_DATA, SYS_STATUS_DATA,
};

use crate::battery::Battery;
use crate::config::SimConfig;
use crate::gondola::{GondolaConfig, GondolaCounters, OUTBOX_CAPACITY};
use crate::laser::{Laser, LaserSample};
use crate::plant::{BlimpState, GRAVITY_MPS2, PHYSICS_STEP, Plant};

/// Laser field of view sent in `DISTANCE_SENSOR` (VL53L1X: 27 degrees), rad.
const LASER_FOV_RAD: f32 = 0.471_238_9;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Stream {
    Heartbeat,
    Status,
    Distance,
    Imu,
}

#[derive(Clone, Debug)]
struct Schedule {
    stream: Stream,
    period: Option<Duration>,
    next_due: Duration,
}

impl Schedule {
    fn new(stream: Stream, rate_hz: f64, enabled: bool) -> Self {
        let period = if enabled && rate_hz.is_finite() && rate_hz > 0.0 {
            Duration::try_from_secs_f64(1.0 / rate_hz)
                .ok()
                .filter(|p| !p.is_zero())
        } else {
            None
        };
        Self {
            stream,
            period,
            // First sample one period after boot, so N seconds hold exactly N * rate samples.
            next_due: period.unwrap_or(Duration::ZERO),
        }
    }
}

/// The whole simulated blimp as the base station sees it: the emulated gondola microcontroller
/// with the plant, laser and battery behind it.
///
/// Drive it like the real gondola: feed received messages to
/// [`SimulatedBlimp::handle_message`], advance time with [`SimulatedBlimp::step`], send what
/// [`SimulatedBlimp::poll_transmit`] returns. Telemetry is
/// sampled at the physics step at which it falls due, so a large `dt` loses nothing.
#[derive(Clone, Debug)]
pub struct SimulatedBlimp {
    config: GondolaConfig,
    plant: Plant,
    laser: Laser,
    battery: Battery,
    command_timeout: Duration,
    commanded: [f32; 4],
    last_command_at: Option<Duration>,
    remainder: Duration,
    schedules: [Schedule; 4],
    outbox: VecDeque<(MavHeader, MavMessage)>,
    sequence: u8,
    counters: GondolaCounters,
    valid_ranges_since_status: u32,
}

impl SimulatedBlimp {
    /// A gondola booting at sim time 0 with the blimp at `initial`. `seed` seeds the air
    /// currents and the laser (independent streams).
    pub fn new(config: SimConfig, seed: u64, initial: BlimpState) -> Self {
        let SimConfig {
            plant,
            laser,
            wind,
            gondola,
            battery,
        } = config;
        let command_timeout = Duration::try_from_secs_f64(gondola.command_timeout_s)
            .unwrap_or(Duration::from_millis(500));
        let schedules = [
            Schedule::new(Stream::Heartbeat, gondola.heartbeat_hz, true),
            Schedule::new(Stream::Status, gondola.battery_hz, true),
            Schedule::new(Stream::Distance, gondola.distance_sensor_hz, true),
            Schedule::new(Stream::Imu, gondola.imu_hz, gondola.imu_enabled),
        ];
        Self {
            config: gondola,
            plant: Plant::new(plant, wind, seed, initial),
            laser: Laser::new(laser, seed),
            battery: Battery::new(battery),
            command_timeout,
            commanded: [0.0; 4],
            last_command_at: None,
            remainder: Duration::ZERO,
            schedules,
            outbox: VecDeque::new(),
            sequence: 0,
            counters: GondolaCounters::default(),
            valid_ranges_since_status: 0,
        }
    }

    /// Handles one message received from the base station at the gondola's time [`SimulatedBlimp::now`].
    pub fn handle_message(&mut self, header: &MavHeader, msg: &MavMessage) {
        let _ = header; // The gondola obeys any sender, as the real firmware does.
        let MavMessage::SET_ACTUATOR_CONTROL_TARGET(cmd) = msg else {
            self.counters.messages_ignored += 1;
            return;
        };
        let for_us = (cmd.target_system == 0 || cmd.target_system == self.config.system_id)
            && (cmd.target_component == 0 || cmd.target_component == self.config.component_id);
        if !for_us {
            self.counters.messages_ignored += 1;
            return;
        }
        let controls = [
            cmd.controls[0],
            cmd.controls[1],
            cmd.controls[2],
            cmd.controls[3],
        ];
        if cmd.group_mlx != 0 || !controls.iter().all(|u| u.is_finite()) {
            self.counters.commands_rejected += 1;
            return;
        }
        self.commanded = controls.map(|u| u.clamp(-1.0, 1.0));
        self.last_command_at = Some(self.now());
        self.counters.commands_accepted += 1;
    }

    /// Advances the simulation by `dt`: whole [`PHYSICS_STEP`]s, the rest carried to the next
    /// call. Motors, battery and failsafe are updated every physics step; telemetry falling due
    /// is queued for [`SimulatedBlimp::poll_transmit`].
    pub fn step(&mut self, dt: Duration) {
        let mut left = self.remainder + dt;
        let h = PHYSICS_STEP.as_secs_f64();
        let limits = [0, 1, 2, 3].map(|i| self.plant.config().thrust_limits_n(i));
        while left >= PHYSICS_STEP {
            let controls = self.controls();
            self.plant.step(controls, PHYSICS_STEP);
            let current_a = self
                .battery
                .load_current_a(self.plant.motor_thrust_n(), limits);
            self.battery.discharge(current_a, h);
            self.emit_due();
            left -= PHYSICS_STEP;
        }
        self.remainder = left;
    }

    /// The next message to send to the base station, oldest first.
    pub fn poll_transmit(&mut self) -> Option<(MavHeader, MavMessage)> {
        self.outbox.pop_front()
    }

    /// Gondola time since boot (whole physics steps; see [`Plant::time`]).
    pub fn now(&self) -> Duration {
        self.plant.time()
    }

    /// The true state of the simulated blimp.
    pub fn truth(&self) -> &BlimpState {
        self.plant.state()
    }

    /// What the motors are commanded now, after the failsafe: the last valid command, or all
    /// zeros when none arrived within `command_timeout_s`.
    pub fn controls(&self) -> [f32; 4] {
        match self.last_command_at {
            Some(at) if self.now().saturating_sub(at) < self.command_timeout => self.commanded,
            _ => [0.0; 4],
        }
    }

    /// The simulated plant.
    pub fn plant(&self) -> &Plant {
        &self.plant
    }

    /// The simulated battery.
    pub fn battery(&self) -> &Battery {
        &self.battery
    }

    /// Counts of accepted, rejected, ignored and dropped messages.
    pub fn counters(&self) -> GondolaCounters {
        self.counters
    }

    fn emit_due(&mut self) {
        let now = self.now();
        for i in 0..self.schedules.len() {
            let schedule = &mut self.schedules[i];
            let Some(period) = schedule.period else {
                continue;
            };
            if schedule.next_due > now {
                continue;
            }
            schedule.next_due += period;
            if schedule.next_due <= now {
                schedule.next_due = now + period;
            }
            match schedule.stream {
                Stream::Heartbeat => self.push(heartbeat()),
                Stream::Status => {
                    let sys = self.sys_status();
                    self.valid_ranges_since_status = 0;
                    self.push(sys);
                    let battery = self.battery_status();
                    self.push(battery);
                }
                Stream::Distance => {
                    let msg = self.distance_sensor();
                    self.push(msg);
                }
                Stream::Imu => {
                    let msg = self.scaled_imu();
                    self.push(msg);
                }
            }
        }
    }

    fn push(&mut self, msg: MavMessage) {
        let header = MavHeader {
            system_id: u32::from(self.config.system_id),
            component_id: self.config.component_id,
            sequence: self.sequence,
        };
        self.sequence = self.sequence.wrapping_add(1);
        if self.outbox.len() >= OUTBOX_CAPACITY {
            self.outbox.pop_front();
            self.counters.messages_dropped += 1;
        }
        self.outbox.push_back((header, msg));
    }

    fn time_boot_ms(&self) -> u32 {
        // MAVLink's time_boot_ms wraps (after 49.7 days).
        (self.now().as_millis() % (1u128 << 32)) as u32
    }

    fn distance_sensor(&mut self) -> MavMessage {
        let sample = self.laser.sample(self.plant.state());
        let range_m = match sample {
            LaserSample::Range(r) => Some(r),
            _ => None,
        };
        if range_m.is_some() {
            self.valid_ranges_since_status += 1;
        }
        let config = self.laser.config();
        let std_cm = config.noise_std_m * 100.0;
        MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
            time_boot_ms: self.time_boot_ms(),
            min_distance: to_u16(config.min_range_m * 100.0),
            max_distance: to_u16(config.max_range_m * 100.0),
            // Below the minimum range the sensor reports 0 (the bridge reads "on the floor");
            // no return at all is UINT16_MAX ("unknown").
            current_distance: match sample {
                LaserSample::Range(r) => to_u16(r * 100.0).min(u16::MAX - 1),
                LaserSample::TooClose => 0,
                LaserSample::NoReturn => u16::MAX,
            },
            mavtype: MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
            id: 0,
            orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
            // Variance in cm^2; UINT8_MAX would mean unknown.
            covariance: (std_cm * std_cm).round().clamp(0.0, 254.0) as u8,
            horizontal_fov: LASER_FOV_RAD,
            vertical_fov: LASER_FOV_RAD,
            quaternion: [0.0; 4],
            signal_quality: match sample {
                LaserSample::Range(_) => 100,
                LaserSample::TooClose => 0,
                LaserSample::NoReturn => 1,
            },
        })
    }

    fn scaled_imu(&self) -> MavMessage {
        let s = self.plant.state();
        let (sr, cr) = s.roll_rad.sin_cos();
        let (sp, cp) = s.pitch_rad.sin_cos();
        let (sy, cy) = s.yaw_rad.sin_cos();
        // Body rates from Euler rates (ZYX).
        let p = s.roll_rate_radps - s.yaw_rate_radps * sp;
        let q = s.pitch_rate_radps * cr + s.yaw_rate_radps * sr * cp;
        let r = -s.pitch_rate_radps * sr + s.yaw_rate_radps * cr * cp;
        // Specific force (acceleration minus gravity) rotated from NED into the body frame. Written
        // out, not `geometry::body_to_ned(..).inverse_transform_vector`: its rows round in another
        // order (`cy * sp * sr` against `sr * sp * cy`), so the IMU's last bits would change.
        let a = self.plant.acceleration_ned_mps2();
        let f = [a[0], a[1], a[2] - GRAVITY_MPS2];
        let fx = cp * cy * f[0] + cp * sy * f[1] - sp * f[2];
        let fy = (sr * sp * cy - cr * sy) * f[0] + (sr * sp * sy + cr * cy) * f[1] + sr * cp * f[2];
        let fz = (cr * sp * cy + sr * sy) * f[0] + (cr * sp * sy - sr * cy) * f[1] + cr * cp * f[2];
        let milli_g = |v: f64| to_i16(v / GRAVITY_MPS2 * 1000.0);
        let milli_rad = |v: f64| to_i16(v * 1000.0);
        MavMessage::SCALED_IMU(SCALED_IMU_DATA {
            time_boot_ms: self.time_boot_ms(),
            xacc: milli_g(fx),
            yacc: milli_g(fy),
            zacc: milli_g(fz),
            xgyro: milli_rad(p),
            ygyro: milli_rad(q),
            zgyro: milli_rad(r),
            xmag: 0,
            ymag: 0,
            zmag: 0,
            temperature: 0, // 0: no temperature.
        })
    }

    fn sys_status(&self) -> MavMessage {
        let mut present = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_LASER_POSITION
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_BATTERY;
        if self.config.imu_enabled {
            present |= MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
                | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL;
        }
        let mut health = present;
        if self.valid_ranges_since_status == 0 {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_LASER_POSITION);
        }
        if self.battery.charge() <= 0.0 {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_BATTERY);
        }
        MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present: present,
            onboard_control_sensors_enabled: present,
            onboard_control_sensors_health: health,
            load: 0,
            voltage_battery: to_u16(self.battery.voltage_v() * 1000.0),
            current_battery: to_i16(self.battery.current_a() * 100.0),
            drop_rate_comm: 0,
            errors_comm: saturate_u16(self.counters.commands_rejected),
            errors_count1: saturate_u16(self.counters.messages_ignored),
            errors_count2: saturate_u16(self.counters.messages_dropped),
            errors_count3: 0,
            errors_count4: 0,
            battery_remaining: self.remaining_percent(),
            onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
        })
    }

    fn battery_status(&self) -> MavMessage {
        let b = &self.battery;
        let mut voltages = [u16::MAX; 10];
        voltages[0] = to_u16(b.voltage_v() * 1000.0);
        let charge_state = match b.charge() {
            c if c > 0.2 => MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_OK,
            c if c > 0.1 => MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_LOW,
            c if c > 0.05 => MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_CRITICAL,
            _ => MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_EMERGENCY,
        };
        MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
            current_consumed: b.consumed_mah().round() as i32,
            energy_consumed: (b.consumed_j() / 100.0).round() as i32, // hJ
            temperature: i16::MAX,                                    // unknown
            voltages,
            current_battery: to_i16(b.current_a() * 100.0),
            id: 0,
            battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
            mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
            battery_remaining: self.remaining_percent(),
            time_remaining: 0, // not provided
            charge_state,
            voltages_ext: [0; 4],
            mode: MavBatteryMode::MAV_BATTERY_MODE_UNKNOWN,
            fault_bitmask: MavBatteryFault::empty(),
        })
    }

    fn remaining_percent(&self) -> i8 {
        (self.battery.charge() * 100.0).round().clamp(0.0, 100.0) as i8
    }
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// Rounds to the nearest u16, saturating (NaN gives 0).
fn to_u16(v: f64) -> u16 {
    v.round().clamp(0.0, f64::from(u16::MAX)) as u16
}

/// Rounds to the nearest i16, saturating (NaN gives 0).
fn to_i16(v: f64) -> i16 {
    v.round().clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

fn saturate_u16(v: u64) -> u16 {
    u16::try_from(v).unwrap_or(u16::MAX)
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::Message;
    use mavlink::dialects::common::SET_ACTUATOR_CONTROL_TARGET_DATA;
    use std::collections::BTreeMap;

    fn base() -> MavHeader {
        MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: 0,
        }
    }

    fn command(controls: [f32; 4]) -> MavMessage {
        let mut all = [0.0; 8];
        all[..4].copy_from_slice(&controls);
        MavMessage::SET_ACTUATOR_CONTROL_TARGET(SET_ACTUATOR_CONTROL_TARGET_DATA {
            time_usec: 0,
            controls: all,
            group_mlx: 0,
            target_system: 1,
            target_component: 158,
        })
    }

    fn hovering() -> BlimpState {
        BlimpState {
            position_ned_m: [0.0, 0.0, -1.5],
            ..BlimpState::default()
        }
    }

    fn drain(g: &mut SimulatedBlimp) -> Vec<(MavHeader, MavMessage)> {
        std::iter::from_fn(|| g.poll_transmit()).collect()
    }

    #[test]
    fn emits_the_right_messages_at_the_right_rates() {
        // A neutrally buoyant blimp in still air, so it really hovers at 1.5 m.
        let mut config = SimConfig::default();
        config.plant.net_weight_n = 0.0;
        config.wind.enabled = false;
        let mut g = SimulatedBlimp::new(config, 1, hovering());
        let mut sent = Vec::new();
        // 10 s of sim time in uneven slices, as a driver loop would.
        let mut t = Duration::ZERO;
        let mut k = 0u64;
        while t < Duration::from_secs(10) {
            let dt =
                Duration::from_micros(7_000 + (k % 5) * 3_000).min(Duration::from_secs(10) - t);
            g.step(dt);
            t += dt;
            k += 1;
            sent.extend(drain(&mut g));
        }
        assert_eq!(g.now(), Duration::from_secs(10));
        let mut counts = BTreeMap::new();
        for (_, msg) in &sent {
            *counts.entry(msg.message_name()).or_insert(0) += 1;
        }
        assert_eq!(counts.get("HEARTBEAT"), Some(&10), "{counts:?}");
        assert_eq!(counts.get("SYS_STATUS"), Some(&10), "{counts:?}");
        assert_eq!(counts.get("BATTERY_STATUS"), Some(&10), "{counts:?}");
        assert_eq!(counts.get("DISTANCE_SENSOR"), Some(&500), "{counts:?}");
        assert_eq!(counts.get("SCALED_IMU"), Some(&500), "{counts:?}");
        assert_eq!(counts.len(), 5, "{counts:?}");

        // Headers: our identity, sequence incrementing (wrapping).
        for (i, (h, _)) in sent.iter().enumerate() {
            assert_eq!((h.system_id, h.component_id), (1, 158));
            assert_eq!(h.sequence, (i % 256) as u8);
        }

        let mut last_ms = 0;
        let mut valid = 0;
        for (_, msg) in &sent {
            match msg {
                MavMessage::HEARTBEAT(hb) => {
                    assert_eq!(hb.mavtype, MavType::MAV_TYPE_ONBOARD_CONTROLLER);
                    assert_eq!(hb.autopilot, MavAutopilot::MAV_AUTOPILOT_INVALID);
                }
                MavMessage::DISTANCE_SENSOR(d) => {
                    assert_eq!(
                        d.orientation,
                        MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270
                    );
                    assert_eq!(d.mavtype, MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER);
                    assert_eq!((d.min_distance, d.max_distance), (4, 400));
                    assert!(d.time_boot_ms > last_ms && d.time_boot_ms % 20 == 0);
                    last_ms = d.time_boot_ms;
                    if d.signal_quality == 100 {
                        // 1.5 m +- 5 sigma of noise.
                        assert!((145..=155).contains(&d.current_distance), "{d:?}");
                        valid += 1;
                    } else {
                        assert_eq!((d.signal_quality, d.current_distance), (1, u16::MAX));
                    }
                }
                MavMessage::SCALED_IMU(imu) => {
                    // Hovering: about -1 g on body z.
                    assert!((imu.zacc + 1000).abs() < 50, "{imu:?}");
                }
                MavMessage::SYS_STATUS(s) => {
                    assert!((4000..=4200).contains(&s.voltage_battery), "{s:?}");
                    assert!(s.current_battery >= 10, "{s:?}"); // idle current 0.1 A
                    assert_eq!(s.battery_remaining, 100);
                }
                MavMessage::BATTERY_STATUS(b) => {
                    assert_eq!(b.mavtype, MavBatteryType::MAV_BATTERY_TYPE_LIPO);
                    assert!((4000..=4200).contains(&b.voltages[0]), "{b:?}");
                    assert_eq!(b.voltages[1], u16::MAX);
                }
                other => panic!("unexpected {other:?}"),
            }
        }
        // The default 1 % dropout rate.
        assert!((480..500).contains(&valid), "{valid} valid ranges");
    }

    #[test]
    fn imu_can_be_switched_off() {
        let mut config = SimConfig::default();
        config.gondola.imu_enabled = false;
        let mut g = SimulatedBlimp::new(config, 1, hovering());
        g.step(Duration::from_secs(2));
        assert!(
            drain(&mut g)
                .iter()
                .all(|(_, m)| m.message_name() != "SCALED_IMU")
        );
    }

    #[test]
    fn failsafe_stops_motors_half_a_second_after_the_last_command() {
        let mut g = SimulatedBlimp::new(SimConfig::default(), 1, hovering());
        assert_eq!(g.controls(), [0.0; 4]);
        g.handle_message(&base(), &command([0.5, 0.5, 0.2, 0.2]));
        assert_eq!(g.controls(), [0.5, 0.5, 0.2, 0.2]);
        g.step(Duration::from_millis(498));
        assert_eq!(g.controls(), [0.5, 0.5, 0.2, 0.2]);
        assert!(g.plant().motor_thrust_n()[0] > 0.02);
        g.step(Duration::from_millis(2));
        assert_eq!(g.controls(), [0.0; 4]);
        // The motors spin down.
        g.step(Duration::from_secs(1));
        assert!(g.plant().motor_thrust_n().iter().all(|t| t.abs() < 1e-5));

        // Commands at 10 Hz keep them running indefinitely.
        for _ in 0..50 {
            g.handle_message(&base(), &command([0.3, 0.3, 0.0, 0.0]));
            g.step(Duration::from_millis(100));
            assert_eq!(g.controls(), [0.3, 0.3, 0.0, 0.0]);
        }
        assert_eq!(g.counters().commands_accepted, 51);
    }

    #[test]
    fn invalid_commands_are_ignored_and_out_of_range_clamped() {
        let mut g = SimulatedBlimp::new(SimConfig::default(), 1, hovering());
        g.handle_message(&base(), &command([2.0, -3.0, 0.5, -0.5]));
        assert_eq!(g.controls(), [1.0, -1.0, 0.5, -0.5]);
        g.step(Duration::from_millis(400));

        // Non-finite values: rejected, and they do not refresh the failsafe either.
        g.handle_message(&base(), &command([f32::NAN, 0.0, 0.0, 0.0]));
        g.handle_message(&base(), &command([0.0, f32::INFINITY, 0.0, 0.0]));
        let mut wrong_group = command([0.1; 4]);
        if let MavMessage::SET_ACTUATOR_CONTROL_TARGET(d) = &mut wrong_group {
            d.group_mlx = 1;
        }
        g.handle_message(&base(), &wrong_group);
        assert_eq!(g.counters().commands_rejected, 3);

        // Not for us, or not a command at all: ignored.
        let mut other_system = command([0.1; 4]);
        if let MavMessage::SET_ACTUATOR_CONTROL_TARGET(d) = &mut other_system {
            d.target_system = 2;
        }
        g.handle_message(&base(), &other_system);
        g.handle_message(&base(), &heartbeat());
        assert_eq!(g.counters().messages_ignored, 2);

        assert_eq!(g.controls(), [1.0, -1.0, 0.5, -0.5]);
        g.step(Duration::from_millis(100));
        assert_eq!(g.controls(), [0.0; 4]);

        // Broadcast addressing is accepted.
        let mut broadcast = command([0.2; 4]);
        if let MavMessage::SET_ACTUATOR_CONTROL_TARGET(d) = &mut broadcast {
            d.target_system = 0;
            d.target_component = 0;
        }
        g.handle_message(&base(), &broadcast);
        assert_eq!(g.controls(), [0.2; 4]);
    }

    #[test]
    fn battery_drains_faster_with_motors_on() {
        let mut idle = SimulatedBlimp::new(SimConfig::default(), 1, hovering());
        let mut busy = SimulatedBlimp::new(SimConfig::default(), 1, hovering());
        for _ in 0..600 {
            idle.step(Duration::from_millis(100));
            busy.handle_message(&base(), &command([1.0, 1.0, 1.0, 1.0]));
            busy.step(Duration::from_millis(100));
        }
        let (i, b) = (idle.battery(), busy.battery());
        assert!(
            i.charge() < 1.0 && b.charge() < i.charge() - 0.05,
            "{i:?} {b:?}"
        );
        assert!(b.voltage_v() < i.voltage_v() - 0.1, "{i:?} {b:?}");
        let status = drain(&mut busy)
            .into_iter()
            .filter_map(|(_, m)| match m {
                MavMessage::BATTERY_STATUS(s) => Some(s),
                _ => None,
            })
            .next_back()
            .expect("battery status sent");
        assert!(status.battery_remaining < 95, "{status:?}");
        assert!(status.current_battery > 150, "{status:?}");
        assert!(status.current_consumed > 15, "{status:?}");
    }

    #[test]
    fn outbox_is_bounded() {
        let mut g = SimulatedBlimp::new(SimConfig::default(), 1, hovering());
        g.step(Duration::from_secs(30));
        assert_eq!(drain(&mut g).len(), OUTBOX_CAPACITY);
        assert!(g.counters().messages_dropped > 0);
    }

    #[test]
    fn same_seed_same_telemetry() {
        let run = |seed| {
            let mut g = SimulatedBlimp::new(SimConfig::default(), seed, hovering());
            let mut out = Vec::new();
            for k in 0..200 {
                let u = (k % 9) as f32 / 9.0;
                g.handle_message(&base(), &command([u, 1.0 - u, 0.3, 0.3]));
                g.step(Duration::from_millis(33));
                out.extend(drain(&mut g));
            }
            (out, *g.truth())
        };
        let (a, ta) = run(4);
        let (b, tb) = run(4);
        let (_, tc) = run(5);
        assert_eq!(a, b);
        assert_eq!(ta, tb);
        assert_ne!(ta, tc);
    }
}
