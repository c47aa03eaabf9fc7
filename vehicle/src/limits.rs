//! One validator for every target: mission items, DO_REPOSITION (COMMAND_LONG and COMMAND_INT,
//! every frame), SET_POSITION_TARGET_LOCAL_NED / GLOBAL_INT, takeoff heights, rally points and
//! speeds are all checked here, against the room, the geofence and the height and speed
//! limits, and refused with the reason.

use std::fmt;

use autopilot::Step;
use missions::{DecodedPlan, Feasibility, GeoOrigin, Geofence, Infeasible, MavMissionResult};
use serde::{Deserialize, Serialize};

/// The room the blimp flies in: the walls and the ceiling, in the room frame (local NED, origin
/// on the floor). Targets must keep [`FlightLimits::wall_margin_m`] from every wall and the
/// ceiling.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoomBounds {
    /// The walls along north (x): `[south wall, north wall]`, m; min < max.
    pub north_m: [f64; 2],
    /// The walls along east (y): `[west wall, east wall]`, m; min < max.
    pub east_m: [f64; 2],
    /// Ceiling height above the floor, m; > 0.
    pub ceiling_m: f64,
}

impl Default for RoomBounds {
    /// The default room of the simulator: 6 m (north) x 5 m (east) x 3 m, centred.
    fn default() -> Self {
        Self {
            north_m: [-3.0, 3.0],
            east_m: [-2.5, 2.5],
            ceiling_m: 3.0,
        }
    }
}

impl RoomBounds {
    /// Checks the bounds themselves (a config file's values): finite, ordered, positive.
    pub fn check(&self) -> Result<(), String> {
        let ok = |r: [f64; 2]| r[0].is_finite() && r[1].is_finite() && r[0] < r[1];
        if !ok(self.north_m) {
            return Err(format!(
                "room.north_m = {:?} must be finite with min < max",
                self.north_m
            ));
        }
        if !ok(self.east_m) {
            return Err(format!(
                "room.east_m = {:?} must be finite with min < max",
                self.east_m
            ));
        }
        if !(self.ceiling_m.is_finite() && self.ceiling_m > 0.0) {
            return Err(format!(
                "room.ceiling_m = {} must be positive",
                self.ceiling_m
            ));
        }
        Ok(())
    }
}

/// The parameter-backed limits on targets.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlightLimits {
    /// Highest target above the floor, m (`GF_MAX_HGT`); the ceiling less the margin caps it
    /// too.
    pub max_height_m: f64,
    /// Distance every target keeps from the walls and the ceiling, m (`GF_MARGIN`).
    pub wall_margin_m: f64,
    /// Fastest commanded speed, m/s (`NAV_SPD_MAX`): DO_CHANGE_SPEED, DO_REPOSITION's speed.
    pub max_speed_mps: f64,
}

impl Default for FlightLimits {
    fn default() -> Self {
        Self {
            max_height_m: 2.5,
            wall_margin_m: 0.3,
            max_speed_mps: 1.0,
        }
    }
}

/// Why a target or speed is refused.
#[derive(Clone, Debug, PartialEq)]
pub enum TargetError {
    /// NaN or infinite coordinates.
    NotFinite,
    /// Closer to a wall than the margin, or beyond it.
    OutsideRoom {
        /// The target, local NED, m.
        ned_m: [f64; 3],
    },
    /// Above the height limit or the ceiling less the margin.
    TooHigh {
        /// Target height, m.
        height_m: f64,
        /// The limit, m.
        max_m: f64,
    },
    /// Below the floor.
    BelowFloor {
        /// Target height, m.
        height_m: f64,
    },
    /// Outside an inclusion zone or inside an exclusion zone of the geofence.
    OutsideFence {
        /// The target, local NED, m.
        ned_m: [f64; 3],
    },
    /// A speed that is not in (0, max].
    Speed {
        /// The speed asked for, m/s.
        speed_mps: f64,
        /// The limit, m/s.
        max_mps: f64,
    },
}

impl fmt::Display for TargetError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TargetError::NotFinite => write!(f, "target not finite"),
            TargetError::OutsideRoom { ned_m } => write!(
                f,
                "target ({:.2}, {:.2}) m outside the room (less its margin)",
                ned_m[0], ned_m[1]
            ),
            TargetError::TooHigh { height_m, max_m } => {
                write!(
                    f,
                    "target height {height_m:.2} m above the limit {max_m:.2} m"
                )
            }
            TargetError::BelowFloor { height_m } => {
                write!(f, "target height {height_m:.2} m below the floor")
            }
            TargetError::OutsideFence { ned_m } => write!(
                f,
                "target ({:.2}, {:.2}) m outside the geofence",
                ned_m[0], ned_m[1]
            ),
            TargetError::Speed { speed_mps, max_mps } => {
                write!(f, "speed {speed_mps} m/s outside (0, {max_mps}]")
            }
        }
    }
}

/// Everything a target is checked against.
#[derive(Clone, Debug, PartialEq)]
pub struct TargetCheck {
    /// The room.
    pub room: RoomBounds,
    /// The limits.
    pub limits: FlightLimits,
    /// The geofence, if one is loaded.
    pub fence: Option<Geofence>,
    /// The room frame's geodetic origin (for global fence vertices).
    pub origin: GeoOrigin,
}

impl TargetCheck {
    /// The highest allowed target height, m.
    pub fn max_height_m(&self) -> f64 {
        self.limits
            .max_height_m
            .min(self.room.ceiling_m - self.limits.wall_margin_m)
    }

    /// Checks a 3-D target (local NED, m).
    pub fn position(&self, ned_m: [f64; 3]) -> Result<(), TargetError> {
        if !ned_m.iter().all(|v| v.is_finite()) {
            return Err(TargetError::NotFinite);
        }
        self.horizontal([ned_m[0], ned_m[1]])?;
        self.height(-ned_m[2])?;
        if let Some(f) = &self.fence
            && !f.contains(&self.origin, ned_m)
        {
            return Err(TargetError::OutsideFence { ned_m });
        }
        Ok(())
    }

    /// Checks a horizontal target (north, east, m) against the room and the fence.
    pub fn horizontal_in_fence(&self, ne_m: [f64; 2]) -> Result<(), TargetError> {
        self.horizontal(ne_m)?;
        let ned_m = [ne_m[0], ne_m[1], 0.0];
        if let Some(f) = &self.fence
            && !f.contains(&self.origin, ned_m)
        {
            return Err(TargetError::OutsideFence { ned_m });
        }
        Ok(())
    }

    fn horizontal(&self, ne_m: [f64; 2]) -> Result<(), TargetError> {
        if !(ne_m[0].is_finite() && ne_m[1].is_finite()) {
            return Err(TargetError::NotFinite);
        }
        let m = self.limits.wall_margin_m;
        let inside = |v: f64, r: [f64; 2]| v >= r[0] + m && v <= r[1] - m;
        if inside(ne_m[0], self.room.north_m) && inside(ne_m[1], self.room.east_m) {
            Ok(())
        } else {
            Err(TargetError::OutsideRoom {
                ned_m: [ne_m[0], ne_m[1], 0.0],
            })
        }
    }

    /// Checks a target height above the floor, m.
    pub fn height(&self, height_m: f64) -> Result<(), TargetError> {
        if !height_m.is_finite() {
            return Err(TargetError::NotFinite);
        }
        if height_m < 0.0 {
            return Err(TargetError::BelowFloor { height_m });
        }
        let max_m = self.max_height_m();
        if height_m > max_m {
            return Err(TargetError::TooHigh { height_m, max_m });
        }
        Ok(())
    }

    /// Checks a commanded speed, m/s.
    pub fn speed(&self, speed_mps: f64) -> Result<(), TargetError> {
        let max_mps = self.limits.max_speed_mps;
        if speed_mps.is_finite() && speed_mps > 0.0 && speed_mps <= max_mps {
            Ok(())
        } else {
            Err(TargetError::Speed { speed_mps, max_mps })
        }
    }

    /// Checks every target of a mission's steps (resolved from where the vehicle is).
    pub fn steps(&self, steps: &[Step]) -> Result<(), (u16, TargetError)> {
        for step in steps {
            let seq = step.seq();
            let r = match step {
                Step::Waypoint { target_ned_m, .. }
                | Step::LoiterTime { target_ned_m, .. }
                | Step::LoiterUnlimited { target_ned_m, .. } => self.position(*target_ned_m),
                Step::Takeoff { height_m, .. } => self.height(*height_m),
                Step::Land {
                    xy_ned_m: Some(xy), ..
                } => self.horizontal_in_fence(*xy),
                Step::ChangeSpeed { speed_mps, .. } => self.speed(*speed_mps),
                Step::Yaw { angle_rad, .. } if !angle_rad.is_finite() => {
                    Err(TargetError::NotFinite)
                }
                _ => Ok(()),
            };
            r.map_err(|e| (seq, e))?;
        }
        Ok(())
    }
}

/// The vehicle's [`Feasibility`] check of uploads: the mission's targets (resolved from
/// `start_ned_m`, as they will be flown) and the rally points must pass [`TargetCheck`]. A
/// fence is accepted as it is; the mission is checked against the fence again at
/// MISSION_START, so a fence uploaded after the mission still counts.
#[derive(Clone, Debug)]
pub struct PlanFeasibility {
    /// The checks.
    pub check: TargetCheck,
    /// Where relative items start from (the vehicle's position), local NED, m.
    pub start_ned_m: [f64; 3],
    /// Takeoff height for a takeoff item without one, m.
    pub takeoff_height_m: f64,
    /// Home (for rally points relative to it), local NED, m.
    pub home_ned_m: [f64; 3],
}

impl Feasibility for PlanFeasibility {
    fn check(&self, plan: &DecodedPlan) -> Result<(), Infeasible> {
        let refuse = |seq: u16, e: TargetError| Infeasible {
            seq,
            result: match e {
                TargetError::Speed { .. } => MavMissionResult::MAV_MISSION_INVALID_PARAM2,
                TargetError::TooHigh { .. } | TargetError::BelowFloor { .. } => {
                    MavMissionResult::MAV_MISSION_INVALID_PARAM7
                }
                _ => MavMissionResult::MAV_MISSION_DENIED,
            },
            reason: format!("item {seq}: {e}"),
        };
        match plan {
            DecodedPlan::Mission(items) => {
                let steps = super::steps::to_steps(
                    items,
                    &self.check.origin,
                    self.start_ned_m,
                    self.takeoff_height_m,
                );
                self.check.steps(&steps).map_err(|(seq, e)| refuse(seq, e))
            }
            DecodedPlan::Rally(points) => {
                for (i, p) in points.iter().enumerate() {
                    let ned = p.resolve(&self.check.origin, self.home_ned_m);
                    self.check.position(ned).map_err(|e| refuse(i as u16, e))?;
                }
                Ok(())
            }
            DecodedPlan::Fence(_) => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn check() -> TargetCheck {
        TargetCheck {
            room: RoomBounds::default(),
            limits: FlightLimits::default(),
            fence: None,
            origin: GeoOrigin::default(),
        }
    }

    #[test]
    fn targets_inside_the_room_pass_and_others_say_why() {
        let c = check();
        assert_eq!(c.position([1.0, -1.0, -1.8]), Ok(()));
        assert!(matches!(
            c.position([2.9, 0.0, -1.0]),
            Err(TargetError::OutsideRoom { .. })
        ));
        assert!(matches!(
            c.position([0.0, 0.0, -1e6]),
            Err(TargetError::TooHigh { .. })
        ));
        assert!(matches!(
            c.position([0.0, 0.0, 0.5]),
            Err(TargetError::BelowFloor { .. })
        ));
        assert_eq!(
            c.position([f64::NAN, 0.0, -1.0]),
            Err(TargetError::NotFinite)
        );
        assert_eq!(
            c.position([0.0, f64::INFINITY, -1.0]),
            Err(TargetError::NotFinite)
        );
        assert_eq!(c.speed(0.5), Ok(()));
        for bad in [0.0, -1.0, 1.01, f64::INFINITY, f64::NAN] {
            assert!(c.speed(bad).is_err(), "{bad}");
        }
        // The ceiling less the margin caps a high height limit.
        let mut high = check();
        high.limits.max_height_m = 10.0;
        assert!((high.max_height_m() - 2.7).abs() < 1e-9);
        assert!(high.height(2.8).is_err());
    }
}
