//! Failsafe settings.

use serde::{Deserialize, Serialize};

/// What to do when a failsafe triggers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailsafeAction {
    /// Do nothing (keep flying the current mode).
    None = 0,
    /// Keep station (position, height, heading).
    Hold = 1,
    /// Hold height, stop horizontal thrust (for lost localization: position is unknown).
    HoldHeight = 2,
    /// Descend on the spot and disarm on the floor.
    Land = 3,
    /// Return to the nearest rally point or home, and land.
    Return = 4,
}

impl FailsafeAction {
    /// From the parameter's integer value (out-of-range values are refused by the table).
    pub fn from_index(i: i32) -> Self {
        match i {
            0 => FailsafeAction::None,
            2 => FailsafeAction::HoldHeight,
            3 => FailsafeAction::Land,
            4 => FailsafeAction::Return,
            _ => FailsafeAction::Hold,
        }
    }
}

/// Failsafe configuration.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailsafeConfig {
    /// Seconds without a GCS heartbeat before the GCS failsafe triggers (armed, in every mode
    /// but a landing or return; in auto only with `gcs_in_auto`).
    pub gcs_timeout_s: f64,
    /// GCS failsafe action.
    pub gcs_action: FailsafeAction,
    /// The GCS failsafe acts in auto (a mission) too; off: a mission goes on without a GCS
    /// (ArduPilot's FS_OPTIONS bit 0 "continue if in auto", inverted).
    pub gcs_in_auto: bool,
    /// Battery remaining at or below which a warning goes out, percent (0 = no warning).
    pub battery_warn_pct: f64,
    /// Battery remaining at or below which the battery action runs, percent (0 = never).
    pub battery_critical_pct: f64,
    /// Low-battery action (at `battery_critical_pct`).
    pub battery_action: FailsafeAction,
    /// What to do when the gondola talks again after it fell silent while armed (its own
    /// watchdog stopped the motors meanwhile).
    pub gondola_action: FailsafeAction,
    /// Seconds without a valid localization fix before the localization failsafe triggers.
    pub localization_timeout_s: f64,
    /// Localization failsafe action.
    pub localization_action: FailsafeAction,
    /// Seconds without a new guided setpoint (SET_POSITION_TARGET_LOCAL_NED stream) before
    /// guided mode falls back to hold.
    pub setpoint_timeout_s: f64,
    /// Geofence breach action.
    pub fence_action: FailsafeAction,
}

impl Default for FailsafeConfig {
    fn default() -> Self {
        Self {
            gcs_timeout_s: 5.0,
            gcs_action: FailsafeAction::Hold,
            gcs_in_auto: false,
            battery_warn_pct: 30.0,
            battery_critical_pct: 15.0,
            battery_action: FailsafeAction::Return,
            gondola_action: FailsafeAction::Land,
            localization_timeout_s: 1.0,
            localization_action: FailsafeAction::HoldHeight,
            setpoint_timeout_s: 3.0,
            fence_action: FailsafeAction::Return,
        }
    }
}
