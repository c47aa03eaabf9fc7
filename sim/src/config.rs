//! The simulator's configuration (one `[sim]` section with sub-tables) and its validation.

use serde::{Deserialize, Serialize};

use crate::battery::BatteryConfig;
use crate::gondola::GondolaConfig;
use crate::laser::LaserConfig;
use crate::plant::{PlantConfig, WindConfig};

/// Everything the simulated gondola needs. Every field has a documented default, so an empty
/// table is a valid configuration.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    /// Blimp dynamics.
    pub plant: PlantConfig,
    /// Downward laser.
    pub laser: LaserConfig,
    /// Air-current disturbance.
    pub wind: WindConfig,
    /// Gondola microcontroller: identity, rates, failsafe.
    pub gondola: GondolaConfig,
    /// Gondola battery.
    pub battery: BatteryConfig,
}

/// A configuration value that cannot be simulated.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    /// A number outside its allowed range (or not finite).
    #[error("sim config: `{field}` = {value} is invalid, expected {expected}")]
    OutOfRange {
        /// Dotted path of the field, e.g. `plant.mass_kg`.
        field: &'static str,
        /// The value found.
        value: f64,
        /// What the value must be.
        expected: &'static str,
    },
    /// A thrust curve whose points are not increasing within [0, 1].
    #[error("sim config: `plant.thrust_curve` point {index} {point:?} is invalid: {reason}")]
    ThrustCurve {
        /// Index of the offending point.
        index: usize,
        /// The point `(command, fraction)`.
        point: (f64, f64),
        /// What is wrong.
        reason: &'static str,
    },
}

const POSITIVE: &str = "a finite number > 0";
const NON_NEGATIVE: &str = "a finite number >= 0";
const FINITE: &str = "a finite number";
const FRACTION: &str = "a number in [0, 1]";

fn check(
    field: &'static str,
    value: f64,
    ok: fn(f64) -> bool,
    expected: &'static str,
) -> Result<(), ConfigError> {
    if value.is_finite() && ok(value) {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            field,
            value,
            expected,
        })
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), ConfigError> {
    check(field, value, |v| v > 0.0, POSITIVE)
}

fn non_negative(field: &'static str, value: f64) -> Result<(), ConfigError> {
    check(field, value, |v| v >= 0.0, NON_NEGATIVE)
}

fn fraction(field: &'static str, value: f64) -> Result<(), ConfigError> {
    check(field, value, |v| (0.0..=1.0).contains(&v), FRACTION)
}

impl SimConfig {
    /// Checks every value. The simulator itself never panics on a bad value, but what it does
    /// with one (a stream that never fires, a motor without lag) is not meaningful, so a loader
    /// should call this and report the error.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let p = &self.plant;
        positive("plant.mass_kg", p.mass_kg)?;
        non_negative("plant.added_mass_xy_kg", p.added_mass_xy_kg)?;
        non_negative("plant.added_mass_z_kg", p.added_mass_z_kg)?;
        non_negative("plant.linear_damping_xy_nspm", p.linear_damping_xy_nspm)?;
        non_negative("plant.linear_damping_z_nspm", p.linear_damping_z_nspm)?;
        non_negative("plant.quadratic_drag_xy_ns2pm2", p.quadratic_drag_xy_ns2pm2)?;
        non_negative("plant.quadratic_drag_z_ns2pm2", p.quadratic_drag_z_ns2pm2)?;
        positive("plant.yaw_inertia_kgm2", p.yaw_inertia_kgm2)?;
        non_negative(
            "plant.yaw_linear_damping_nmsprad",
            p.yaw_linear_damping_nmsprad,
        )?;
        non_negative(
            "plant.yaw_quadratic_damping_nms2prad2",
            p.yaw_quadratic_damping_nms2prad2,
        )?;
        check("plant.net_weight_n", p.net_weight_n, |_| true, FINITE)?;
        non_negative("plant.motor_time_constant_s", p.motor_time_constant_s)?;
        non_negative("plant.forward_thrust_max_n", p.forward_thrust_max_n)?;
        fraction("plant.reverse_thrust_ratio", p.reverse_thrust_ratio)?;
        non_negative("plant.vertical_up_thrust_max_n", p.vertical_up_thrust_max_n)?;
        non_negative(
            "plant.vertical_down_thrust_max_n",
            p.vertical_down_thrust_max_n,
        )?;
        non_negative("plant.motor_lever_arm_m", p.motor_lever_arm_m)?;
        non_negative("plant.cg_below_cb_m", p.cg_below_cb_m)?;
        check(
            "plant.thrust_line_below_cb_m",
            p.thrust_line_below_cb_m,
            |_| true,
            FINITE,
        )?;
        positive("plant.swing_inertia_kgm2", p.swing_inertia_kgm2)?;
        non_negative("plant.swing_damping_nmsprad", p.swing_damping_nmsprad)?;
        non_negative(
            "plant.floor_friction_coefficient",
            p.floor_friction_coefficient,
        )?;
        positive("plant.ceiling_height_m", p.ceiling_height_m)?;
        let mut previous = (0.0, 0.0);
        for (index, &point) in p.thrust_curve.iter().enumerate() {
            let (command, frac) = point;
            let reason = if !(command.is_finite() && frac.is_finite()) {
                Some("not finite")
            } else if !(0.0..=1.0).contains(&command) || !(0.0..=1.0).contains(&frac) {
                Some("outside [0, 1]")
            } else if command <= previous.0 || frac < previous.1 {
                Some("command must increase strictly and fraction must not decrease")
            } else {
                None
            };
            if let Some(reason) = reason {
                return Err(ConfigError::ThrustCurve {
                    index,
                    point,
                    reason,
                });
            }
            previous = point;
        }

        let w = &self.wind;
        non_negative("wind.force_std_xy_n", w.force_std_xy_n)?;
        non_negative("wind.force_std_z_n", w.force_std_z_n)?;
        non_negative("wind.torque_std_yaw_nm", w.torque_std_yaw_nm)?;
        positive("wind.correlation_time_s", w.correlation_time_s)?;

        let l = &self.laser;
        non_negative("laser.noise_std_m", l.noise_std_m)?;
        non_negative("laser.min_range_m", l.min_range_m)?;
        check("laser.max_range_m", l.max_range_m, |v| v > 0.0, POSITIVE)?;
        if l.max_range_m <= l.min_range_m {
            return Err(ConfigError::OutOfRange {
                field: "laser.max_range_m",
                value: l.max_range_m,
                expected: "greater than laser.min_range_m",
            });
        }
        fraction("laser.dropout_probability", l.dropout_probability)?;

        let g = &self.gondola;
        positive("gondola.command_timeout_s", g.command_timeout_s)?;
        positive("gondola.heartbeat_hz", g.heartbeat_hz)?;
        positive("gondola.distance_sensor_hz", g.distance_sensor_hz)?;
        positive("gondola.battery_hz", g.battery_hz)?;
        if g.imu_enabled {
            positive("gondola.imu_hz", g.imu_hz)?;
        }

        let b = &self.battery;
        positive("battery.capacity_mah", b.capacity_mah)?;
        fraction("battery.initial_charge", b.initial_charge)?;
        non_negative("battery.internal_resistance_ohm", b.internal_resistance_ohm)?;
        non_negative("battery.idle_current_a", b.idle_current_a)?;
        non_negative("battery.motor_full_current_a", b.motor_full_current_a)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_valid() {
        assert_eq!(SimConfig::default().validate(), Ok(()));
    }

    #[test]
    fn invalid_values_are_reported_with_their_field() {
        let mut c = SimConfig::default();
        c.plant.mass_kg = f64::NAN;
        assert!(matches!(
            c.validate(),
            Err(ConfigError::OutOfRange {
                field: "plant.mass_kg",
                ..
            })
        ));
        let mut c = SimConfig::default();
        c.gondola.imu_hz = 0.0;
        assert!(c.validate().is_err());
        let mut c = SimConfig::default();
        c.plant.thrust_curve = vec![(0.5, 0.5), (0.4, 0.9)];
        assert!(matches!(
            c.validate(),
            Err(ConfigError::ThrustCurve { index: 1, .. })
        ));
        let mut c = SimConfig::default();
        c.laser.max_range_m = 0.01;
        assert!(c.validate().is_err());
    }

    #[test]
    fn toml_round_trip_partial_tables_and_unknown_keys() {
        let c = SimConfig::default();
        let text = toml::to_string(&c).expect("serializes");
        let back: SimConfig = toml::from_str(&text).expect("parses");
        assert_eq!(back, c);
        let empty: SimConfig = toml::from_str("").expect("empty is default");
        assert_eq!(empty, c);
        let partial: SimConfig =
            toml::from_str("[wind]\nenabled = false\n[gondola]\nimu_hz = 25.0\n").expect("parses");
        assert!(!partial.wind.enabled);
        assert_eq!(partial.wind.correlation_time_s, 5.0);
        assert_eq!(partial.gondola.imu_hz, 25.0);
        assert!(toml::from_str::<SimConfig>("[plant]\nmass = 1.0\n").is_err());
        assert!(toml::from_str::<SimConfig>("[plnat]\n").is_err());
    }
}
