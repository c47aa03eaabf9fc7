//! Guided setpoints: SET_POSITION_TARGET_LOCAL_NED and SET_POSITION_TARGET_GLOBAL_INT, as a
//! stream (guided falls back to hold when it stops). Position only: velocity- and
//! acceleration-only setpoints are refused, as the three PIDs fly to points. Every target goes
//! through the vehicle's one validator.

use std::time::Duration;

use mavlink::dialects::common::*;

use super::Vehicle;

impl Vehicle {
    pub(super) fn handle_setpoint_local(
        &mut self,
        now: Duration,
        sp: &SET_POSITION_TARGET_LOCAL_NED_DATA,
    ) {
        // Position bits must be set (type_mask bits 0..2 clear); velocity/acceleration-only
        // setpoints are not supported by the three PIDs.
        let ignore_pos = sp.type_mask.bits() & 0b111 != 0;
        if ignore_pos || !(sp.x.is_finite() && sp.y.is_finite() && sp.z.is_finite()) {
            self.text(
                MavSeverity::MAV_SEVERITY_WARNING,
                "SET_POSITION_TARGET_LOCAL_NED needs a position".into(),
            );
            return;
        }
        let (x, y, z) = match sp.coordinate_frame {
            MavFrame::MAV_FRAME_LOCAL_NED => (f64::from(sp.x), f64::from(sp.y), f64::from(sp.z)),
            MavFrame::MAV_FRAME_LOCAL_ENU => (f64::from(sp.y), f64::from(sp.x), -f64::from(sp.z)),
            MavFrame::MAV_FRAME_LOCAL_OFFSET_NED => {
                let p = self.last_input.pose.position_ned_m;
                (
                    p[0] + f64::from(sp.x),
                    p[1] + f64::from(sp.y),
                    p[2] + f64::from(sp.z),
                )
            }
            f => {
                self.text(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("setpoint frame {f:?} not supported"),
                );
                return;
            }
        };
        let yaw_ignored = sp.type_mask.bits() & (1 << 10) != 0;
        let yaw = (!yaw_ignored && sp.yaw.is_finite()).then_some(f64::from(sp.yaw));
        self.apply_setpoint(now, [x, y, z], yaw);
    }

    // The *_INT frame names are superseded by the plain ones but still sent by ground stations.
    #[allow(deprecated)]
    pub(super) fn handle_setpoint_global(
        &mut self,
        now: Duration,
        sp: &SET_POSITION_TARGET_GLOBAL_INT_DATA,
    ) {
        let ignore_pos = sp.type_mask.bits() & 0b111 != 0;
        if ignore_pos || !sp.alt.is_finite() {
            self.text(
                MavSeverity::MAV_SEVERITY_WARNING,
                "SET_POSITION_TARGET_GLOBAL_INT needs a position".into(),
            );
            return;
        }
        let origin = self.config.origin;
        let (lat, lon) = (f64::from(sp.lat_int) / 1e7, f64::from(sp.lon_int) / 1e7);
        let down = match sp.coordinate_frame {
            MavFrame::MAV_FRAME_GLOBAL_INT | MavFrame::MAV_FRAME_GLOBAL => {
                origin.alt_amsl_m - f64::from(sp.alt)
            }
            MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            | MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT => -f64::from(sp.alt),
            f => {
                self.text(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("setpoint frame {f:?} not supported"),
                );
                return;
            }
        };
        let ned = origin.to_ned(lat, lon, origin.alt_amsl_m);
        let yaw_ignored = sp.type_mask.bits() & (1 << 10) != 0;
        let yaw = (!yaw_ignored && sp.yaw.is_finite()).then_some(f64::from(sp.yaw));
        self.apply_setpoint(now, [ned[0], ned[1], down], yaw);
    }

    /// Flies to a validated setpoint (local NED, m) in guided mode.
    fn apply_setpoint(&mut self, now: Duration, ned_m: [f64; 3], yaw_rad: Option<f64>) {
        if !self.checked_target("setpoint", ned_m) {
            return;
        }
        let was = self.mode();
        self.manual = false;
        self.autopilot.set_guided_target(ned_m, yaw_rad);
        self.takeoff_target_ned_m = None;
        self.guided_setpoint_at = Some(now);
        self.guided_streaming = true;
        if was != self.mode() {
            self.mode_changed();
        }
    }
}
