//! The parameter table: every PID gain, limit, acceptance radius, target height, failsafe
//! setting and telemetry rate under a stable name (at most 16 characters), type-checked and
//! range-checked. Values travel as MAVLink PARAM_VALUE floats; integer parameters use the
//! byte-wise encoding (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE: the i32's bytes in the
//! float field), as PX4 does.

use std::collections::BTreeMap;

use autopilot::AutopilotConfig;
use mavlink::dialects::common::MavParamType;
use serde::{Deserialize, Serialize};

use super::failsafe::{FailsafeAction, FailsafeConfig};
use super::limits::FlightLimits;

/// Everything the parameter protocol can change.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Settings {
    /// Gains, limits, guidance.
    pub autopilot: AutopilotConfig,
    /// What to do, and after how long, when localization, the gondola, the ground station or
    /// the battery is lost.
    pub failsafe: FailsafeConfig,
    /// Limits on targets (height, wall margin, speed).
    pub limits: FlightLimits,
    /// Position telemetry rate (LOCAL_POSITION_NED, ATTITUDE cap), Hz.
    pub pose_rate_hz: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            autopilot: AutopilotConfig::default(),
            failsafe: FailsafeConfig::default(),
            limits: FlightLimits::default(),
            pose_rate_hz: 30.0,
        }
    }
}

/// How a parameter is typed on the wire.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamKind {
    /// MAV_PARAM_TYPE_REAL32.
    Real,
    /// MAV_PARAM_TYPE_INT32 (byte-wise in the float field).
    Int,
}

struct ParamDef {
    name: &'static str,
    kind: ParamKind,
    min: f64,
    max: f64,
    get: fn(&Settings) -> f64,
    set: fn(&mut Settings, f64),
}

macro_rules! real {
    ($name:literal, $min:expr, $max:expr, $($field:ident).+) => {
        ParamDef { name: $name, kind: ParamKind::Real, min: $min, max: $max, get: |s| s.$($field).+ as f64, set: |s, v| s.$($field).+ = v }
    };
}

/// A failsafe action: an integer 0..=4 (none, hold, hold height, land, return).
macro_rules! action {
    ($name:literal, $field:ident) => {
        ParamDef {
            name: $name,
            kind: ParamKind::Int,
            min: 0.0,
            max: 4.0,
            get: |s| f64::from(s.failsafe.$field as i32),
            set: |s, v| s.failsafe.$field = FailsafeAction::from_index(v as i32),
        }
    };
}

const TABLE: &[ParamDef] = &[
    real!("DIST_KP", 0.0, 10.0, autopilot.distance.kp),
    real!("DIST_KI", 0.0, 10.0, autopilot.distance.ki),
    real!("DIST_KD", 0.0, 10.0, autopilot.distance.kd),
    real!("DIST_IMAX", 0.0, 1.0, autopilot.distance.integral_limit),
    real!("DIST_OMAX", 0.0, 1.0, autopilot.distance.output_limit),
    real!("HGT_KP", 0.0, 10.0, autopilot.height.kp),
    real!("HGT_KI", 0.0, 10.0, autopilot.height.ki),
    real!("HGT_KD", 0.0, 10.0, autopilot.height.kd),
    real!("HGT_IMAX", 0.0, 1.0, autopilot.height.integral_limit),
    real!("HGT_OMAX", 0.0, 1.0, autopilot.height.output_limit),
    real!("HDG_KP", 0.0, 1.0, autopilot.heading.kp),
    real!("HDG_KI", 0.0, 1.0, autopilot.heading.ki),
    real!("HDG_KD", 0.0, 1.0, autopilot.heading.kd),
    real!("HDG_IMAX", 0.0, 0.1, autopilot.heading.integral_limit),
    real!("HDG_OMAX", 0.0, 0.1, autopilot.heading.output_limit),
    real!(
        "NAV_ACC_RAD",
        0.02,
        5.0,
        autopilot.guidance.acceptance_radius_m
    ),
    real!("NAV_STA_RAD", 0.0, 5.0, autopilot.guidance.station_radius_m),
    real!("NAV_CRUISE", 0.02, 2.0, autopilot.guidance.cruise_speed_mps),
    real!(
        "NAV_SPD_GAIN",
        0.0,
        10.0,
        autopilot.guidance.speed_gain_n_per_mps
    ),
    real!(
        "NAV_APPR_GAIN",
        0.05,
        10.0,
        autopilot.guidance.approach_gain_per_s
    ),
    real!("NAV_DRIFT_GAIN", 0.0, 10.0, autopilot.guidance.drift_gain),
    real!(
        "NAV_DRIFT_MAX",
        0.0,
        1.5,
        autopilot.guidance.max_drift_correction_rad
    ),
    real!(
        "NAV_FADE_START",
        0.0,
        3.2,
        autopilot.guidance.fade_start_rad
    ),
    real!("NAV_FADE_END", 0.0, 3.2, autopilot.guidance.fade_end_rad),
    real!(
        "NAV_TKOFF_ALT",
        0.2,
        3.0,
        autopilot.guidance.takeoff_height_m
    ),
    real!(
        "NAV_HGT_TOL",
        0.01,
        1.0,
        autopilot.guidance.height_tolerance_m
    ),
    real!(
        "NAV_YAW_TOL",
        0.005,
        1.0,
        autopilot.guidance.yaw_tolerance_rad
    ),
    real!(
        "NAV_DESC_RATE",
        0.02,
        1.0,
        autopilot.guidance.descent_rate_mps
    ),
    real!("NAV_LAND_HGT", 0.0, 0.5, autopilot.guidance.landed_height_m),
    real!("MIX_LEVER_ARM", 0.005, 0.5, autopilot.mixer.lever_arm_m),
    real!("FS_GCS_TIMEOUT", 0.5, 120.0, failsafe.gcs_timeout_s),
    action!("FS_GCS_ACTION", gcs_action),
    real!("FS_LOC_TIMEOUT", 0.1, 60.0, failsafe.localization_timeout_s),
    action!("FS_LOC_ACTION", localization_action),
    real!("FS_SETPT_TIMEOUT", 0.1, 60.0, failsafe.setpoint_timeout_s),
    action!("FS_FENCE_ACTION", fence_action),
    ParamDef {
        name: "FS_GCS_AUTO",
        kind: ParamKind::Int,
        min: 0.0,
        max: 1.0,
        get: |s| f64::from(u8::from(s.failsafe.gcs_in_auto)),
        set: |s, v| s.failsafe.gcs_in_auto = v >= 0.5,
    },
    real!("FS_BATT_WARN", 0.0, 100.0, failsafe.battery_warn_pct),
    real!("FS_BATT_CRIT", 0.0, 100.0, failsafe.battery_critical_pct),
    action!("FS_BATT_ACTION", battery_action),
    action!("FS_GNDL_ACTION", gondola_action),
    ParamDef {
        name: "NAV_GUIDANCE",
        kind: ParamKind::Int,
        min: 0.0,
        max: 1.0,
        get: |s| f64::from(s.autopilot.guidance.steering.index()),
        set: |s, v| {
            if let Some(steering) = autopilot::Steering::from_index(v as i32) {
                s.autopilot.guidance.steering = steering;
            }
        },
    },
    real!("NAV_LOOKAHEAD", 0.1, 5.0, autopilot.guidance.lookahead_m),
    real!("NAV_CRN_TURN", 0.0, 1.0, autopilot.guidance.corner_turn_m),
    real!("NAV_CRN_SPD", 0.0, 1.0, autopilot.guidance.corner_speed_mps),
    real!(
        "NAV_LAND_FIN",
        0.0,
        3.0,
        autopilot.guidance.final_descent_height_m
    ),
    real!("NAV_XT_I", 0.0, 2.0, autopilot.guidance.xt_integral_per_s),
    real!("NAV_DRIFT_TAU", 0.0, 5.0, autopilot.guidance.drift_filter_s),
    real!(
        "NAV_STA_CAPT",
        0.02,
        1.0,
        autopilot.guidance.station_capture_m
    ),
    real!("TEL_POSE_HZ", 1.0, 100.0, pose_rate_hz),
    real!("GF_MAX_HGT", 0.2, 10.0, limits.max_height_m),
    real!("GF_MARGIN", 0.0, 1.5, limits.wall_margin_m),
    real!("NAV_SPD_MAX", 0.05, 2.0, limits.max_speed_mps),
];

/// Why a PARAM_SET was refused.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ParamError {
    /// No such name.
    #[error("unknown parameter {0:?}")]
    Unknown(String),
    /// Wrong wire type.
    #[error("parameter {name} is {expected:?}, got {got:?}")]
    WrongType {
        /// The parameter's name (16 characters at most, as PARAM_SET carries it).
        name: &'static str,
        /// Its type.
        expected: ParamKind,
        /// What was sent.
        got: MavParamType,
    },
    /// Outside its range.
    #[error("parameter {name} = {value} is outside [{min}, {max}]")]
    OutOfRange {
        /// The parameter's name.
        name: &'static str,
        /// Value sent, in the parameter's unit.
        value: f64,
        /// Smallest value accepted, in the parameter's unit.
        min: f64,
        /// Largest value accepted, in the parameter's unit.
        max: f64,
    },
}

/// One parameter as it goes on the wire.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamValue {
    /// Name, at most 16 characters.
    pub name: &'static str,
    /// Index in the table.
    pub index: u16,
    /// Wire value (byte-wise encoded for integers).
    pub wire_value: f32,
    /// Wire type.
    pub param_type: MavParamType,
}

/// Number of parameters.
pub fn count() -> u16 {
    TABLE.len() as u16
}

fn to_wire(def: &ParamDef, index: usize, settings: &Settings) -> ParamValue {
    let v = (def.get)(settings);
    let (wire_value, param_type) = match def.kind {
        ParamKind::Real => (v as f32, MavParamType::MAV_PARAM_TYPE_REAL32),
        ParamKind::Int => (
            f32::from_bits((v as i32) as u32),
            MavParamType::MAV_PARAM_TYPE_INT32,
        ),
    };
    ParamValue {
        name: def.name,
        index: index as u16,
        wire_value,
        param_type,
    }
}

/// The parameter at `index`.
pub fn by_index(settings: &Settings, index: u16) -> Option<ParamValue> {
    TABLE
        .get(usize::from(index))
        .map(|d| to_wire(d, usize::from(index), settings))
}

/// The parameter called `name`.
pub fn by_name(settings: &Settings, name: &str) -> Option<ParamValue> {
    TABLE
        .iter()
        .position(|d| d.name == name)
        .map(|i| to_wire(&TABLE[i], i, settings))
}

/// Sets `name` from a PARAM_SET. Integers must be sent as INT32 (byte-wise) or as a float
/// holding a whole number (C-cast clients); reals as REAL32.
pub fn set(
    settings: &mut Settings,
    name: &str,
    wire_value: f32,
    param_type: MavParamType,
) -> Result<ParamValue, ParamError> {
    let index = TABLE
        .iter()
        .position(|d| d.name == name)
        .ok_or_else(|| ParamError::Unknown(name.to_string()))?;
    let def = &TABLE[index];
    let value = match (def.kind, param_type) {
        (ParamKind::Real, MavParamType::MAV_PARAM_TYPE_REAL32) => f64::from(wire_value),
        (ParamKind::Int, MavParamType::MAV_PARAM_TYPE_INT32) => {
            f64::from(wire_value.to_bits() as i32)
        }
        (ParamKind::Int, MavParamType::MAV_PARAM_TYPE_REAL32) if wire_value.fract() == 0.0 => {
            f64::from(wire_value)
        }
        (kind, got) => {
            return Err(ParamError::WrongType {
                name: def.name,
                expected: kind,
                got,
            });
        }
    };
    if !value.is_finite() || value < def.min || value > def.max {
        return Err(ParamError::OutOfRange {
            name: def.name,
            value,
            min: def.min,
            max: def.max,
        });
    }
    (def.set)(settings, value);
    Ok(to_wire(def, index, settings))
}

/// All values by name (for persistence).
pub fn snapshot(settings: &Settings) -> BTreeMap<String, f64> {
    TABLE
        .iter()
        .map(|d| (d.name.to_string(), (d.get)(settings)))
        .collect()
}

/// Applies saved values; unknown names and out-of-range values are reported and skipped.
pub fn restore(settings: &mut Settings, saved: &BTreeMap<String, f64>) -> Vec<ParamError> {
    let mut errors = Vec::new();
    for (name, value) in saved {
        match TABLE.iter().find(|d| d.name == name) {
            None => errors.push(ParamError::Unknown(name.clone())),
            Some(d) if !(value.is_finite() && *value >= d.min && *value <= d.max) => {
                errors.push(ParamError::OutOfRange {
                    name: d.name,
                    value: *value,
                    min: d.min,
                    max: d.max,
                })
            }
            Some(d) => (d.set)(settings, *value),
        }
    }
    errors
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_unique_and_short_and_defaults_in_range() {
        let s = Settings::default();
        let mut seen = std::collections::HashSet::new();
        for (i, d) in TABLE.iter().enumerate() {
            assert!(d.name.len() <= 16, "{}", d.name);
            assert!(seen.insert(d.name), "duplicate {}", d.name);
            let v = (d.get)(&s);
            assert!(
                v >= d.min && v <= d.max,
                "{} default {v} outside range",
                d.name
            );
            assert_eq!(by_index(&s, i as u16).map(|p| p.name), Some(d.name));
        }
    }

    #[test]
    fn set_checks_type_and_range_and_applies() {
        let mut s = Settings::default();
        let v = set(&mut s, "DIST_KP", 0.2, MavParamType::MAV_PARAM_TYPE_REAL32).expect("set");
        assert_eq!(v.wire_value, 0.2);
        assert!((s.autopilot.distance.kp - 0.2).abs() < 1e-6);
        assert!(matches!(
            set(&mut s, "DIST_KP", -1.0, MavParamType::MAV_PARAM_TYPE_REAL32),
            Err(ParamError::OutOfRange { .. })
        ));
        assert!(matches!(
            set(&mut s, "NOPE", 1.0, MavParamType::MAV_PARAM_TYPE_REAL32),
            Err(ParamError::Unknown(_))
        ));
        assert!(matches!(
            set(&mut s, "DIST_KP", 1.0, MavParamType::MAV_PARAM_TYPE_INT32),
            Err(ParamError::WrongType { .. })
        ));
        // Integers byte-wise, and C-cast whole floats.
        let v = set(
            &mut s,
            "FS_GCS_ACTION",
            f32::from_bits(2),
            MavParamType::MAV_PARAM_TYPE_INT32,
        )
        .expect("int");
        assert_eq!(v.wire_value.to_bits(), 2);
        set(
            &mut s,
            "FS_GCS_ACTION",
            1.0,
            MavParamType::MAV_PARAM_TYPE_REAL32,
        )
        .expect("c-cast");
        assert_eq!(s.failsafe.gcs_action as i32, 1);
    }

    #[test]
    fn snapshot_restore_round_trip() {
        let mut s = Settings::default();
        s.autopilot.heading.kd = 0.02;
        let snap = snapshot(&s);
        let mut t = Settings::default();
        assert!(restore(&mut t, &snap).is_empty());
        assert_eq!(t, s);
        let mut bad = BTreeMap::new();
        bad.insert("DIST_KP".to_string(), 99.0);
        bad.insert("GONE".to_string(), 1.0);
        assert_eq!(restore(&mut t, &bad).len(), 2);
        assert_eq!(t, s, "nothing applied");
    }
}
