//! The configuration file: one TOML file with a section per crate. Every section and field
//! is optional and has a documented default; unknown fields are errors.
//!
//! ```toml
//! [vehicle]        # vehicle::VehicleConfig: system_id, component_id, origin
//! [settings]       # parameters: [settings.autopilot.*], [settings.failsafe], pose_rate_hz
//! [sim]            # sim::SimConfig: plant, laser, wind, gondola, battery
//! [localization]   # truth-localization noise
//! [estimator]      # autopilot::EstimatorConfig
//! [zenoh]          # link::mirror::MirrorConfig: mode, listen, connect, namespace, ...
//! [security]       # SecurityConfig: signing_key_file, allow_unsigned_loopback
//! ```
//!
//! [`Config::load`] validates what it parsed ([`Config::validate`]): every parameter-backed
//! setting within its parameter's range (the same table PARAM_SET checks), every float finite,
//! and the other numbers where nonsense or a panic would follow; each error names the key.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use autopilot::EstimatorConfig;
use serde::{Deserialize, Serialize};
use vehicle::VehicleConfig;
use vehicle::params::{self, ParamError, Settings};

use crate::localization::TruthNoise;

/// The whole configuration.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Vehicle identity and origin.
    pub vehicle: VehicleConfig,
    /// Parameter-backed settings (gains, limits, failsafes).
    pub settings: Settings,
    /// The simulator.
    pub sim: sim::SimConfig,
    /// Noise of the `truth` localization source.
    pub localization: TruthNoise,
    /// The pose filter.
    pub estimator: EstimatorConfig,
    /// The Zenoh telemetry mirror (`blimp sim`; CLI flags apply on top).
    pub zenoh: link::mirror::MirrorConfig,
    /// MAVLink 2 message signing (`--signing-key` and `--allow-unsigned-loopback` apply on top).
    pub security: SecurityConfig,
}

/// The `[security]` section: MAVLink 2 message signing.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SecurityConfig {
    /// A file holding the 32-byte signing key as 64 hex characters (mode 0600). Default: none,
    /// signing off unless SETUP_SIGNING set a key in the state directory.
    pub signing_key_file: Option<PathBuf>,
    /// With a key, still accept unsigned frames from this machine (127.0.0.0/8, ::1).
    /// Default: false.
    pub allow_unsigned_loopback: bool,
}

impl SecurityConfig {
    /// Reads the key file, if one is configured (a file others can read is logged as a
    /// warning).
    pub fn signing_options(&self) -> anyhow::Result<link::signing::SigningOptions> {
        Ok(link::signing::SigningOptions {
            key: self.signing_key()?,
            allow_unsigned_loopback: self.allow_unsigned_loopback,
        })
    }

    /// The key of `signing_key_file`, `None` without one.
    pub fn signing_key(&self) -> anyhow::Result<Option<link::signing::SigningKey>> {
        let Some(path) = &self.signing_key_file else {
            return Ok(None);
        };
        let file = link::signing::SigningKey::load(path)?;
        if let Some(w) = &file.warning {
            tracing::warn!("{w}");
        }
        Ok(Some(file.key))
    }
}

impl Config {
    /// Loads a file; `None` gives the defaults.
    pub fn load(path: Option<&Path>) -> anyhow::Result<Self> {
        let Some(path) = path else {
            return Ok(Self::default());
        };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        let config: Self =
            toml::from_str(&text).with_context(|| format!("parsing config {}", path.display()))?;
        config
            .validate()
            .with_context(|| format!("invalid config {}", path.display()))?;
        Ok(config)
    }

    /// Checks every value; the error names the first bad key (`settings.pose_rate_hz = NaN is
    /// outside [1, 100] (parameter TEL_POSE_HZ)`).
    pub fn validate(&self) -> anyhow::Result<()> {
        self.validate_settings()?;
        let tree = toml::Value::try_from(self).context("re-reading the configuration")?;
        every_float_finite("", &tree)?;
        self.sim.validate().context("in [sim]")?;
        let o = &self.vehicle.origin;
        within("vehicle.origin.lat_deg", o.lat_deg, -89.9, 89.9)?;
        within("vehicle.origin.lon_deg", o.lon_deg, -180.0, 180.0)?;
        within("vehicle.origin.alt_amsl_m", o.alt_amsl_m, -1000.0, 10_000.0)?;
        self.vehicle
            .room
            .check()
            .map_err(|e| anyhow::anyhow!("vehicle.{e}"))?;
        for (key, id) in [
            ("vehicle.system_id", self.vehicle.system_id),
            ("vehicle.component_id", self.vehicle.component_id),
        ] {
            if id == 0 {
                bail!("{key} = 0 is the broadcast address; use 1 to 255");
            }
        }
        let e = &self.estimator;
        for (key, v) in [
            ("estimator.accel_std_mps2", e.accel_std_mps2),
            (
                "estimator.vertical_accel_std_mps2",
                e.vertical_accel_std_mps2,
            ),
            ("estimator.yaw_accel_std_radps2", e.yaw_accel_std_radps2),
            ("estimator.position_std_m", e.position_std_m),
            ("estimator.yaw_std_rad", e.yaw_std_rad),
            ("estimator.height_std_m", e.height_std_m),
            (
                "estimator.gyro_yaw_rate_std_radps",
                e.gyro_yaw_rate_std_radps,
            ),
            (
                "estimator.thrust_model.accel_std_mps2",
                e.thrust_model.accel_std_mps2,
            ),
        ] {
            // Variances of zero (or that square to zero) divide by zero in the filter.
            within(key, v, 1e-6, 100.0)?;
        }
        within("estimator.gate_sigma", e.gate_sigma, 0.1, 1000.0)?;
        let m = &e.thrust_model;
        within("estimator.thrust_model.mass_kg", m.mass_kg, 1e-3, 100.0)?;
        within(
            "estimator.thrust_model.linear_damping_nspm",
            m.linear_damping_nspm,
            0.0,
            100.0,
        )?;
        within(
            "estimator.thrust_model.quadratic_drag_ns2pm2",
            m.quadratic_drag_ns2pm2,
            0.0,
            100.0,
        )?;
        within(
            "estimator.thrust_model.motor_time_constant_s",
            m.motor_time_constant_s,
            0.0,
            10.0,
        )?;
        let l = &self.localization;
        within("localization.position_std_m", l.position_std_m, 0.0, 10.0)?;
        within(
            "localization.yaw_std_rad",
            l.yaw_std_rad,
            0.0,
            std::f64::consts::PI,
        )?;
        within(
            "localization.outlier_probability",
            l.outlier_probability,
            0.0,
            1.0,
        )?;
        within("localization.outlier_size_m", l.outlier_size_m, 0.0, 100.0)?;
        Ok(())
    }

    /// The parameter-backed settings go through the parameter table's ranges; the rest of
    /// `[settings]` (the mixer's motor curves) through checks of its own.
    fn validate_settings(&self) -> anyhow::Result<()> {
        let mut keys: Option<BTreeMap<String, String>> = None;
        for (name, value) in params::snapshot(&self.settings) {
            let mut scratch = Settings::default();
            let one = BTreeMap::from([(name.clone(), value)]);
            if let Some(ParamError::OutOfRange {
                name,
                value,
                min,
                max,
            }) = params::restore(&mut scratch, &one).into_iter().next()
            {
                let keys = keys.get_or_insert_with(parameter_keys);
                let key = keys.get(name).map_or("settings", String::as_str);
                bail!("{key} = {value} is outside [{min}, {max}] (parameter {name})");
            }
        }
        let mixer = &self.settings.autopilot.mixer;
        for (motor, curve) in [
            ("left", &mixer.left),
            ("right", &mixer.right),
            ("vertical_1", &mixer.vertical_1),
            ("vertical_2", &mixer.vertical_2),
        ] {
            let key = format!("settings.autopilot.mixer.{motor}");
            within(
                &format!("{key}.max_forward_n"),
                curve.max_forward_n,
                0.0,
                100.0,
            )?;
            within(
                &format!("{key}.max_reverse_n"),
                curve.max_reverse_n,
                0.0,
                100.0,
            )?;
            let mut previous = (0.0, 0.0);
            for (i, &(command, fraction)) in curve.points.iter().enumerate() {
                let inside = (0.0..=1.0).contains(&command) && (0.0..=1.0).contains(&fraction);
                if !inside || command <= previous.0 || fraction < previous.1 {
                    bail!(
                        "{key}.points[{i}] = ({command}, {fraction}): points must lie in [0, 1], the command increasing strictly and the fraction not decreasing"
                    );
                }
                previous = (command, fraction);
            }
        }
        Ok(())
    }
}

/// The TOML key of every parameter (`TEL_POSE_HZ` -> `settings.pose_rate_hz`), found by
/// changing one number of the default `[settings]` at a time and seeing which parameter moves:
/// the parameter table stays the one place that says which field a parameter is.
fn parameter_keys() -> BTreeMap<String, String> {
    let defaults = Settings::default();
    let base = params::snapshot(&defaults);
    let Ok(tree) = toml::Value::try_from(&defaults) else {
        return BTreeMap::new();
    };
    let mut leaves = Vec::new();
    number_leaves(&mut Vec::new(), &tree, &mut leaves);
    let mut keys = BTreeMap::new();
    for path in leaves {
        let mut changed = tree.clone();
        if let Some(toml::Value::Float(v)) = leaf_mut(&mut changed, &path) {
            *v += 0.125;
        }
        let Ok(settings) = changed.try_into::<Settings>() else {
            continue;
        };
        for (name, value) in params::snapshot(&settings) {
            if base.get(&name) != Some(&value) {
                keys.insert(name, format!("settings.{}", path.join(".")));
            }
        }
    }
    keys
}

fn number_leaves(path: &mut Vec<String>, v: &toml::Value, out: &mut Vec<Vec<String>>) {
    match v {
        toml::Value::Float(_) => out.push(path.clone()),
        toml::Value::Table(t) => {
            for (k, child) in t {
                path.push(k.clone());
                number_leaves(path, child, out);
                path.pop();
            }
        }
        _ => {}
    }
}

fn leaf_mut<'a>(v: &'a mut toml::Value, path: &[String]) -> Option<&'a mut toml::Value> {
    path.iter().try_fold(v, |v, k| v.get_mut(k.as_str()))
}

/// Every float of the configuration (at `prefix`) is finite.
fn every_float_finite(prefix: &str, v: &toml::Value) -> anyhow::Result<()> {
    match v {
        toml::Value::Float(f) if !f.is_finite() => {
            bail!("{prefix} = {f} is not a finite number")
        }
        toml::Value::Table(t) => {
            for (k, child) in t {
                let key = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                every_float_finite(&key, child)?;
            }
        }
        toml::Value::Array(a) => {
            for (i, child) in a.iter().enumerate() {
                every_float_finite(&format!("{prefix}[{i}]"), child)?;
            }
        }
        _ => {}
    }
    Ok(())
}

fn within(key: &str, v: f64, min: f64, max: f64) -> anyhow::Result<()> {
    if !(v.is_finite() && v >= min && v <= max) {
        bail!("{key} = {v} is outside [{min}, {max}]");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The error (with its causes) of loading `text` as a config file.
    fn load_error(text: &str) -> String {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("blimp.toml");
        std::fs::write(&path, text).expect("write");
        let err = Config::load(Some(&path)).expect_err(text);
        format!("{err:#}")
    }

    #[test]
    fn defaults_are_valid_and_every_parameter_has_a_key() {
        Config::default().validate().expect("defaults");
        let keys = parameter_keys();
        // Every real parameter; the integer ones are enums or booleans in TOML (the failsafe
        // actions, FS_GCS_AUTO), checked by their type.
        let all = params::snapshot(&Settings::default());
        let unmapped: Vec<&String> = all.keys().filter(|n| !keys.contains_key(*n)).collect();
        assert!(unmapped.len() < all.len() / 4, "{unmapped:?}");
        for name in unmapped {
            let p = params::by_name(&Settings::default(), name).expect("listed");
            assert_eq!(
                p.param_type,
                mavlink::dialects::common::MavParamType::MAV_PARAM_TYPE_INT32,
                "the real parameter {name} has no TOML key: {keys:?}"
            );
        }
        assert_eq!(keys["TEL_POSE_HZ"], "settings.pose_rate_hz");
        assert_eq!(keys["DIST_KP"], "settings.autopilot.distance.kp");
        assert_eq!(
            keys["FS_LOC_TIMEOUT"],
            "settings.failsafe.localization_timeout_s"
        );
    }

    #[test]
    fn parameter_backed_settings_go_through_the_parameter_ranges() {
        let err = load_error("[settings]\npose_rate_hz = nan\n");
        assert!(
            err.contains("settings.pose_rate_hz = NaN is outside [1, 100] (parameter TEL_POSE_HZ)"),
            "{err}"
        );
        let err = load_error("[settings]\npose_rate_hz = 1000.0\n");
        assert!(err.contains("settings.pose_rate_hz = 1000"), "{err}");
        let err = load_error(
            "[settings.autopilot.distance]\nkp = -0.5\nki = 0.0\nkd = 0.1\nintegral_limit = 0.01\noutput_limit = 0.2\n",
        );
        assert!(
            err.contains(
                "settings.autopilot.distance.kp = -0.5 is outside [0, 10] (parameter DIST_KP)"
            ),
            "{err}"
        );
        let err = load_error("[settings.failsafe]\ngcs_timeout_s = inf\n");
        assert!(
            err.contains("settings.failsafe.gcs_timeout_s = inf"),
            "{err}"
        );
        assert!(err.contains("blimp.toml"), "the file is named: {err}");
    }

    #[test]
    fn other_numbers_are_checked_and_named() {
        for (text, key) in [
            (
                "[vehicle.origin]\nlat_deg = nan\nlon_deg = 8.5\nalt_amsl_m = 400.0\n",
                "vehicle.origin.lat_deg = NaN",
            ),
            (
                "[vehicle.origin]\nlat_deg = 47.0\nlon_deg = 200.0\nalt_amsl_m = 400.0\n",
                "vehicle.origin.lon_deg = 200",
            ),
            ("[vehicle]\nsystem_id = 0\n", "vehicle.system_id = 0"),
            (
                "[estimator]\nposition_std_m = 0.0\n",
                "estimator.position_std_m = 0",
            ),
            (
                "[estimator.thrust_model]\nmass_kg = 0.0\n",
                "estimator.thrust_model.mass_kg = 0",
            ),
            (
                "[estimator]\ngyro_yaw_rate_std_radps = nan\n",
                "estimator.gyro_yaw_rate_std_radps = NaN",
            ),
            (
                "[estimator]\ngate_sigma = -inf\n",
                "estimator.gate_sigma = -inf",
            ),
            (
                "[localization]\noutlier_probability = 2.0\n",
                "localization.outlier_probability = 2",
            ),
            (
                "[localization]\noutlier_size_m = -1.0\n",
                "localization.outlier_size_m = -1",
            ),
            (
                "[localization]\nyaw_std_rad = nan\n",
                "localization.yaw_std_rad = NaN",
            ),
            (
                "[settings.autopilot.mixer.left]\nmax_forward_n = inf\nmax_reverse_n = 0.1\n",
                "settings.autopilot.mixer.left.max_forward_n = inf",
            ),
            (
                "[settings.autopilot.mixer.right]\nmax_forward_n = 0.1\nmax_reverse_n = 0.1\npoints = [[0.5, 0.5], [0.4, 0.9]]\n",
                "settings.autopilot.mixer.right.points[1] = (0.4, 0.9)",
            ),
            ("[sim.plant]\nmass_kg = nan\n", "plant.mass_kg"),
            (
                "[sim.wind]\ncorrelation_time_s = inf\n",
                "sim.wind.correlation_time_s = inf",
            ),
        ] {
            let err = load_error(text);
            assert!(err.contains(key), "{text}: {err}");
        }
    }

    #[test]
    fn wrong_types_name_the_key() {
        let err = load_error("[settings]\npose_rate_hz = \"fast\"\n");
        assert!(err.contains("pose_rate_hz"), "{err}");
        let err = load_error("[settings.failsafe]\ngcs_action = 7\n");
        assert!(err.contains("gcs_action"), "{err}");
        let err = load_error("[vehicle]\nsystem_id = 300\n");
        assert!(err.contains("system_id"), "{err}");
    }
}
