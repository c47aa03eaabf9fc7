//! Failsafes: their settings (what to do, after how long) and the checks the vehicle runs every
//! step (GCS link, localization, battery, gondola link), with the action each one takes.

use std::time::Duration;

use autopilot::Mode;
use mavlink::dialects::common::*;
use serde::{Deserialize, Serialize};

use crate::modes::VehicleMode;
use crate::{BatteryLevel, StepInput, Vehicle};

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

impl Vehicle {
    pub(crate) fn failsafes(&mut self, now: Duration, input: &StepInput) {
        let fs = self.settings.failsafe;
        // GCS link loss: armed, in every mode but a landing or a return (those already end the
        // flight); in auto only with FS_GCS_AUTO.
        if let Some(last) = self.last_gcs_heartbeat {
            let lost =
                now.saturating_sub(last).as_secs_f64() > fs.gcs_timeout_s * self.peer_clock_scale;
            let acts_in_mode = match self.mode() {
                VehicleMode::Auto(Mode::Land | Mode::Return) => false,
                VehicleMode::Auto(Mode::Auto) => fs.gcs_in_auto,
                _ => true,
            };
            if lost && !self.gcs_failsafe_active && self.autopilot.armed() && acts_in_mode {
                self.gcs_failsafe_active = true;
                self.text(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format!(
                        "GCS link lost for {:.1} s: failsafe {:?}",
                        fs.gcs_timeout_s, fs.gcs_action
                    ),
                );
                self.failsafe_action(fs.gcs_action);
            }
        }
        self.battery_failsafe(input);
        self.gondola_failsafe(input);
        // Geofence: a breach while armed triggers the fence action once; back inside re-arms it.
        if let Some(fence) = &self.fence {
            let inside = fence.contains(&self.config.origin, input.pose.position_ned_m);
            if !inside && !self.fence_breached && self.autopilot.armed() && input.pose_valid {
                self.fence_breached = true;
                self.text(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format!("geofence breached: failsafe {:?}", fs.fence_action),
                );
                self.failsafe_action(fs.fence_action);
            } else if inside && self.fence_breached {
                self.fence_breached = false;
                self.text(
                    MavSeverity::MAV_SEVERITY_INFO,
                    "back inside the geofence".into(),
                );
            }
        }
        // Guided setpoint stream loss.
        if self.guided_streaming
            && self.mode() == VehicleMode::Auto(Mode::Guided)
            && let Some(at) = self.guided_setpoint_at
            && now.saturating_sub(at).as_secs_f64() > fs.setpoint_timeout_s * self.peer_clock_scale
        {
            self.guided_streaming = false;
            self.text(
                MavSeverity::MAV_SEVERITY_WARNING,
                "guided setpoints stopped: hold".into(),
            );
            self.failsafe_action(FailsafeAction::Hold);
        }
        // Localization loss.
        if input.pose_valid {
            self.localization_lost_since = None;
            if self.localization_failsafe_active {
                self.localization_failsafe_active = false;
                self.autopilot.set_horizontal_inhibit(false);
                self.text(
                    MavSeverity::MAV_SEVERITY_INFO,
                    "localization regained".into(),
                );
            }
        } else {
            let since = *self.localization_lost_since.get_or_insert(now);
            if !self.localization_failsafe_active
                && now.saturating_sub(since).as_secs_f64() > fs.localization_timeout_s
                && self.autopilot.armed()
            {
                self.localization_failsafe_active = true;
                self.text(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format!(
                        "no valid localization for {:.1} s: failsafe {:?}",
                        fs.localization_timeout_s, fs.localization_action
                    ),
                );
                self.failsafe_action(fs.localization_action);
            }
        }
    }

    /// Low battery: a warning at FS_BATT_WARN, the action at FS_BATT_CRIT (each once per
    /// flight; the warning again when disarmed and re-armed).
    pub(crate) fn battery_failsafe(&mut self, input: &StepInput) {
        let fs = self.settings.failsafe;
        let Some(pct) = input.battery.remaining_pct.map(f64::from) else {
            return;
        };
        if !self.autopilot.armed() {
            self.battery_level = BatteryLevel::Ok;
            return;
        }
        if self.battery_level == BatteryLevel::Ok
            && fs.battery_warn_pct > 0.0
            && pct <= fs.battery_warn_pct
        {
            self.battery_level = BatteryLevel::Warned;
            self.text(
                MavSeverity::MAV_SEVERITY_WARNING,
                format!("battery low: {pct:.0} % remaining"),
            );
        }
        if self.battery_level != BatteryLevel::Critical
            && fs.battery_critical_pct > 0.0
            && pct <= fs.battery_critical_pct
        {
            self.battery_level = BatteryLevel::Critical;
            self.text(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                format!(
                    "battery critical: {pct:.0} % remaining: failsafe {:?}",
                    fs.battery_action
                ),
            );
            self.failsafe_action(fs.battery_action);
        }
    }

    /// The gondola fell silent (its own watchdog stops the motors after 0.5 s without a
    /// command): say so; once it talks again while armed, run FS_GNDL_ACTION.
    pub(crate) fn gondola_failsafe(&mut self, input: &StepInput) {
        match (self.gondola_silent, input.gondola_online) {
            (false, false) if self.boot.is_some_and(|b| self.now > b) && self.gondola_heard => {
                self.gondola_silent = true;
                self.text(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    if self.autopilot.armed() {
                        "gondola silent: motors stopped by its watchdog".to_string()
                    } else {
                        "gondola silent".to_string()
                    },
                );
            }
            (true, true) => {
                self.gondola_silent = false;
                let action = self.settings.failsafe.gondola_action;
                if self.autopilot.armed() {
                    self.text(
                        MavSeverity::MAV_SEVERITY_WARNING,
                        format!("gondola back: failsafe {action:?}"),
                    );
                    self.failsafe_action(action);
                } else {
                    self.text(MavSeverity::MAV_SEVERITY_INFO, "gondola back".into());
                }
            }
            _ => {}
        }
        self.gondola_heard |= input.gondola_online;
    }

    pub(crate) fn failsafe_action(&mut self, action: FailsafeAction) {
        let pose = self.last_input.pose;
        match action {
            FailsafeAction::None => {}
            FailsafeAction::Hold => {
                self.manual = false;
                let _ = self.autopilot.set_mode(Mode::Hold, &pose);
                self.mode_changed();
            }
            FailsafeAction::HoldHeight => {
                self.manual = false;
                let _ = self.autopilot.set_mode(Mode::Hold, &pose);
                self.autopilot.set_horizontal_inhibit(true);
                self.mode_changed();
            }
            FailsafeAction::Land => {
                self.manual = false;
                let _ = self.autopilot.set_mode(Mode::Land, &pose);
                self.mode_changed();
            }
            FailsafeAction::Return => {
                self.manual = false;
                let _ = self.autopilot.set_mode(Mode::Return, &pose);
                self.mode_changed();
            }
        }
    }
}
