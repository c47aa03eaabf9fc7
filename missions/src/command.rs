//! Typed mission items: positions, commands, and the decoder from [`RawItem`].

use geometry::wrap_pi;
use mavlink::dialects::common::MavMissionResult;
use serde::{Deserialize, Serialize};

use crate::geo::GeoOrigin;
use crate::raw::{FRAME_MISSION, MissionType, RawItem};

use MavMissionResult::{
    MAV_MISSION_INVALID, MAV_MISSION_INVALID_PARAM1, MAV_MISSION_INVALID_PARAM2,
    MAV_MISSION_INVALID_PARAM3, MAV_MISSION_INVALID_PARAM4, MAV_MISSION_INVALID_PARAM5_X,
    MAV_MISSION_INVALID_PARAM6_Y, MAV_MISSION_INVALID_PARAM7, MAV_MISSION_INVALID_SEQUENCE,
    MAV_MISSION_UNSUPPORTED, MAV_MISSION_UNSUPPORTED_FRAME,
};

/// `MAV_CMD` numbers this crate understands.
pub(crate) mod cmd {
    pub const NAV_WAYPOINT: u16 = 16;
    pub const NAV_LOITER_UNLIM: u16 = 17;
    pub const NAV_LOITER_TIME: u16 = 19;
    pub const NAV_RETURN_TO_LAUNCH: u16 = 20;
    pub const NAV_LAND: u16 = 21;
    pub const NAV_TAKEOFF: u16 = 22;
    pub const NAV_DELAY: u16 = 93;
    pub const CONDITION_YAW: u16 = 115;
    pub const DO_SET_ROI_LOCATION: u16 = 195;
    pub const DO_SET_ROI_NONE: u16 = 197;
    pub const DO_SET_ROI: u16 = 201;
    pub const DO_JUMP: u16 = 177;
    pub const DO_CHANGE_SPEED: u16 = 178;
    pub const NAV_FENCE_POLYGON_VERTEX_INCLUSION: u16 = 5001;
    pub const NAV_FENCE_POLYGON_VERTEX_EXCLUSION: u16 = 5002;
    pub const NAV_FENCE_CIRCLE_INCLUSION: u16 = 5003;
    pub const NAV_FENCE_CIRCLE_EXCLUSION: u16 = 5004;
    pub const NAV_RALLY_POINT: u16 = 5100;
}

/// What a global altitude is measured from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AltitudeRef {
    /// Above mean sea level (`MAV_FRAME_GLOBAL`).
    Amsl,
    /// Above home (`MAV_FRAME_GLOBAL_RELATIVE_ALT`). Home is the local origin, on the floor.
    RelativeHome,
    /// Above terrain (`MAV_FRAME_GLOBAL_TERRAIN_ALT`). Indoors the terrain is the flat floor, so
    /// this resolves like [`AltitudeRef::RelativeHome`].
    Terrain,
}

impl AltitudeRef {
    fn frame(self) -> u8 {
        match self {
            Self::Amsl => 0,
            Self::RelativeHome => 3,
            Self::Terrain => 10,
        }
    }

    /// Local NED `z` (down) of an altitude with this reference.
    fn to_down_m(self, origin: &GeoOrigin, alt_m: f64) -> f64 {
        match self {
            Self::Amsl => origin.alt_amsl_m - alt_m,
            Self::RelativeHome | Self::Terrain => -alt_m,
        }
    }
}

/// Where a mission item goes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Position {
    /// Room frame, NED metres (`MAV_FRAME_LOCAL_NED`; `MAV_FRAME_LOCAL_ENU` is converted).
    Local {
        /// `[north, east, down]`, metres.
        ned_m: [f64; 3],
    },
    /// A geodetic point (`MAV_FRAME_GLOBAL*`), converted through the [`GeoOrigin`].
    Global {
        /// Latitude, degrees.
        lat_deg: f64,
        /// Longitude, degrees.
        lon_deg: f64,
        /// Altitude, metres above `alt`.
        alt_m: f64,
        /// What `alt_m` is measured from.
        alt: AltitudeRef,
    },
    /// Relative to where the vehicle is when the item starts (`MAV_FRAME_LOCAL_OFFSET_NED`).
    Offset {
        /// `[north, east, down]` offset, metres.
        ned_m: [f64; 3],
    },
    /// The vehicle's current horizontal position, at the given altitude: a global item with
    /// latitude = longitude = 0 (as pymavlink scripts send takeoff and land, and PX4 reads them).
    Current {
        /// Altitude, metres above `alt`.
        alt_m: f64,
        /// What `alt_m` is measured from.
        alt: AltitudeRef,
    },
}

impl Position {
    /// The target in local NED metres, given the origin and the vehicle's position when the
    /// item starts. Relative and terrain altitudes are heights above the origin (home is on the
    /// floor at the origin).
    pub fn resolve(&self, origin: &GeoOrigin, current_ned_m: [f64; 3]) -> [f64; 3] {
        match *self {
            Self::Local { ned_m } => ned_m,
            Self::Global {
                lat_deg,
                lon_deg,
                alt_m,
                alt,
            } => {
                let [n, e, _] = origin.to_ned(lat_deg, lon_deg, origin.alt_amsl_m);
                [n, e, alt.to_down_m(origin, alt_m)]
            }
            Self::Offset { ned_m } => [
                current_ned_m[0] + ned_m[0],
                current_ned_m[1] + ned_m[1],
                current_ned_m[2] + ned_m[2],
            ],
            Self::Current { alt_m, alt } => [
                current_ned_m[0],
                current_ned_m[1],
                alt.to_down_m(origin, alt_m),
            ],
        }
    }

    /// Decode `(frame, x, y, z)` of a positional item. `allow_current` turns lat = lon = 0 in
    /// a global frame into [`Position::Current`]; otherwise that is an invalid position.
    pub(crate) fn decode(
        frame: u8,
        x: i32,
        y: i32,
        z: f32,
        allow_current: bool,
    ) -> Result<Self, MavMissionResult> {
        let alt = match frame {
            0 | 5 => Some(AltitudeRef::Amsl),
            3 | 6 => Some(AltitudeRef::RelativeHome),
            10 | 11 => Some(AltitudeRef::Terrain),
            1 | 4 | 7 => None,
            _ => return Err(MAV_MISSION_UNSUPPORTED_FRAME),
        };
        if x == i32::MAX {
            return Err(MAV_MISSION_INVALID_PARAM5_X);
        }
        if y == i32::MAX {
            return Err(MAV_MISSION_INVALID_PARAM6_Y);
        }
        if !z.is_finite() {
            return Err(MAV_MISSION_INVALID_PARAM7);
        }
        let z = f64::from(z);
        if let Some(alt) = alt {
            if x == 0 && y == 0 {
                return if allow_current {
                    Ok(Self::Current { alt_m: z, alt })
                } else {
                    Err(MAV_MISSION_INVALID_PARAM5_X)
                };
            }
            let lat_deg = f64::from(x) * 1e-7;
            let lon_deg = f64::from(y) * 1e-7;
            if !(-90.0..=90.0).contains(&lat_deg) {
                return Err(MAV_MISSION_INVALID_PARAM5_X);
            }
            if !(-180.0..=180.0).contains(&lon_deg) {
                return Err(MAV_MISSION_INVALID_PARAM6_Y);
            }
            return Ok(Self::Global {
                lat_deg,
                lon_deg,
                alt_m: z,
                alt,
            });
        }
        let a = f64::from(x) * 1e-4;
        let b = f64::from(y) * 1e-4;
        Ok(match frame {
            1 => Self::Local { ned_m: [a, b, z] },
            // ENU: x east, y north, z up.
            4 => Self::Local { ned_m: [b, a, -z] },
            _ => Self::Offset { ned_m: [a, b, z] },
        })
    }

    /// `(frame, x, y, z)` on the wire. Global positions use frames 0/3/10 with degE7 (as
    /// QGroundControl sends them), local ones frame 1 with metres x 1e4.
    pub(crate) fn encode(&self) -> (u8, i32, i32, f32) {
        fn e7(deg: f64) -> i32 {
            (deg * 1e7).round() as i32
        }
        fn e4(m: f64) -> i32 {
            (m * 1e4).round() as i32
        }
        match *self {
            Self::Local { ned_m } => (1, e4(ned_m[0]), e4(ned_m[1]), ned_m[2] as f32),
            Self::Offset { ned_m } => (7, e4(ned_m[0]), e4(ned_m[1]), ned_m[2] as f32),
            Self::Global {
                lat_deg,
                lon_deg,
                alt_m,
                alt,
            } => (alt.frame(), e7(lat_deg), e7(lon_deg), alt_m as f32),
            Self::Current { alt_m, alt } => (alt.frame(), 0, 0, alt_m as f32),
        }
    }
}

/// A mission command, decoded from `MAV_CMD` and its parameters (angles in radians here,
/// degrees on the wire).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Command {
    /// `MAV_CMD_NAV_WAYPOINT` (16).
    Waypoint {
        /// Target position.
        position: Position,
        /// Time to hold at the waypoint, seconds (param1; NaN reads as 0).
        hold_s: f32,
        /// Acceptance radius, metres (param2); `None` (0 or NaN on the wire) uses the default.
        acceptance_radius_m: Option<f32>,
        /// Heading at the waypoint, radians in (-pi, pi] (param4, degrees); `None` (NaN) keeps
        /// the navigator's heading mode (face the next waypoint).
        yaw_rad: Option<f32>,
    },
    /// `MAV_CMD_NAV_TAKEOFF` (22): climb to the position's altitude.
    Takeoff {
        /// Target position (usually [`Position::Current`] with the takeoff height).
        position: Position,
    },
    /// `MAV_CMD_NAV_LAND` (21): descend to the floor at the position (altitude ignored).
    Land {
        /// Where to land.
        position: Position,
    },
    /// `MAV_CMD_NAV_LOITER_TIME` (19).
    LoiterTime {
        /// Where to loiter.
        position: Position,
        /// How long, seconds (param1).
        time_s: f32,
    },
    /// `MAV_CMD_NAV_LOITER_UNLIM` (17): hold there until the mission is moved on.
    LoiterUnlimited {
        /// Where to loiter.
        position: Position,
    },
    /// `MAV_CMD_NAV_RETURN_TO_LAUNCH` (20).
    ReturnToLaunch,
    /// `MAV_CMD_DO_JUMP` (177).
    DoJump {
        /// Item to jump to (param1).
        target_seq: u16,
        /// How many times to jump before falling through (param2).
        repeat: u16,
    },
    /// `MAV_CMD_DO_CHANGE_SPEED` (178), horizontal speed (speed type 0 or 1; indoors air speed
    /// and ground speed are the same).
    ChangeSpeed {
        /// New cruise speed, metres per second (param2), > 0.
        speed_mps: f32,
    },
    /// `MAV_CMD_CONDITION_YAW` (115).
    ConditionYaw {
        /// Absolute: target heading in (-pi, pi]. Relative: offset from the current heading,
        /// positive clockwise (negative when param3 = -1).
        angle_rad: f32,
        /// Turn rate, rad/s (param2, deg/s on the wire); `None` (0) uses the default.
        rate_radps: Option<f32>,
        /// `true` when param4 = 1 (relative to the current heading).
        relative: bool,
        /// Turn direction (param3: 1 clockwise, -1 counter-clockwise); `None` (0) takes the
        /// shortest way.
        clockwise: Option<bool>,
    },
    /// `MAV_CMD_NAV_DELAY` (93): stay where the previous item left the blimp for a time (what
    /// MAVSDK sends for a mission item's `loiter_time_s`). Only a delay in seconds (param1 >=
    /// 0); a time of day (param1 = -1, params 2-4) is refused.
    Delay {
        /// How long, seconds (param1).
        time_s: f32,
    },
    /// `MAV_CMD_DO_SET_ROI_LOCATION` (195), `MAV_CMD_DO_SET_ROI` (201) with `MAV_ROI_LOCATION`,
    /// `MAV_CMD_DO_SET_ROI_NONE` (197): the blimp has no gimbal, so it turns to face the point
    /// (from where the previous item left it) before it goes on; `None` clears it (nothing to
    /// do).
    RegionOfInterest {
        /// The point to face; `None` for ROI none.
        position: Option<Position>,
    },
}

/// One decoded item of a `MissionType::Mission` plan.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MissionItem {
    /// Sequence number, 0-based.
    pub seq: u16,
    /// What to do.
    pub command: Command,
    /// Move on to the next item when this one completes.
    pub autocontinue: bool,
}

/// An integer-valued parameter in `0..=u16::MAX`.
fn as_u16(v: f32) -> Option<u16> {
    if v.is_finite() && v >= 0.0 && v <= f32::from(u16::MAX) && v.fract() == 0.0 {
        Some(v as u16)
    } else {
        None
    }
}

/// Decode one item of a mission plan (`MissionType::Mission`).
///
/// Frames: global 0, 3, 10 and their `_INT` twins 5, 6, 11 (x/y degE7 in all of them, as
/// QGroundControl sends), local NED 1, local ENU 4 (converted to NED), local offset NED 7.
/// Commands without a position accept `MAV_FRAME_MISSION` (2) or any of those frames and ignore
/// x/y/z. Errors are the `MAV_MISSION_RESULT` to NACK with: `UNSUPPORTED_FRAME`,
/// `UNSUPPORTED` (command), `INVALID_PARAMn` (the offending field), `INVALID` (an item that is
/// not a mission item). `DO_JUMP` targets are checked by [`decode_mission`].
pub fn decode_item(raw: &RawItem) -> Result<MissionItem, MavMissionResult> {
    if raw.mission_type != MissionType::Mission {
        return Err(MAV_MISSION_INVALID);
    }
    let [p1, p2, p3, p4] = raw.params;
    let position = |allow_current: bool| {
        if raw.frame == FRAME_MISSION {
            return Err(MAV_MISSION_UNSUPPORTED_FRAME);
        }
        Position::decode(raw.frame, raw.x, raw.y, raw.z, allow_current)
    };
    let non_positional_frame = || match raw.frame {
        0..=7 | 10 | 11 => Ok(()),
        _ => Err(MAV_MISSION_UNSUPPORTED_FRAME),
    };
    let command = match raw.command {
        cmd::NAV_WAYPOINT => {
            let hold_s = if p1.is_nan() { 0.0 } else { p1 };
            if !hold_s.is_finite() || hold_s < 0.0 {
                return Err(MAV_MISSION_INVALID_PARAM1);
            }
            let acceptance_radius_m = if p2.is_nan() || p2 == 0.0 {
                None
            } else if p2.is_finite() && p2 > 0.0 {
                Some(p2)
            } else {
                return Err(MAV_MISSION_INVALID_PARAM2);
            };
            let yaw_rad = if p4.is_nan() {
                None
            } else if p4.is_finite() {
                Some(wrap_pi(f64::from(p4).to_radians()) as f32)
            } else {
                return Err(MAV_MISSION_INVALID_PARAM4);
            };
            Command::Waypoint {
                position: position(true)?,
                hold_s,
                acceptance_radius_m,
                yaw_rad,
            }
        }
        cmd::NAV_TAKEOFF => Command::Takeoff {
            position: position(true)?,
        },
        cmd::NAV_LAND => Command::Land {
            position: position(true)?,
        },
        cmd::NAV_LOITER_TIME => {
            if !p1.is_finite() || p1 < 0.0 {
                return Err(MAV_MISSION_INVALID_PARAM1);
            }
            Command::LoiterTime {
                position: position(true)?,
                time_s: p1,
            }
        }
        cmd::NAV_LOITER_UNLIM => Command::LoiterUnlimited {
            position: position(true)?,
        },
        cmd::NAV_RETURN_TO_LAUNCH => {
            non_positional_frame()?;
            Command::ReturnToLaunch
        }
        cmd::DO_JUMP => {
            non_positional_frame()?;
            let target_seq = as_u16(p1).ok_or(MAV_MISSION_INVALID_PARAM1)?;
            let repeat = as_u16(p2).ok_or(MAV_MISSION_INVALID_PARAM2)?;
            if target_seq == raw.seq {
                return Err(MAV_MISSION_INVALID_PARAM1);
            }
            Command::DoJump { target_seq, repeat }
        }
        cmd::DO_CHANGE_SPEED => {
            non_positional_frame()?;
            // Speed type: 0 airspeed, 1 ground speed (the same indoors); climb/descent
            // speeds (2, 3) are not supported.
            if !(p1.is_nan() || p1 == 0.0 || p1 == 1.0) {
                return Err(MAV_MISSION_INVALID_PARAM1);
            }
            if !p2.is_finite() || p2 <= 0.0 {
                return Err(MAV_MISSION_INVALID_PARAM2);
            }
            Command::ChangeSpeed { speed_mps: p2 }
        }
        cmd::CONDITION_YAW => {
            non_positional_frame()?;
            if !p1.is_finite() || !(0.0..=360.0).contains(&p1) {
                return Err(MAV_MISSION_INVALID_PARAM1);
            }
            let rate_radps = if p2.is_nan() || p2 == 0.0 {
                None
            } else if p2.is_finite() && p2 > 0.0 {
                Some(p2.to_radians())
            } else {
                return Err(MAV_MISSION_INVALID_PARAM2);
            };
            let clockwise = match p3 {
                d if d.is_nan() || d == 0.0 => None,
                1.0 => Some(true),
                -1.0 => Some(false),
                _ => return Err(MAV_MISSION_INVALID_PARAM3),
            };
            let relative = match p4 {
                r if r.is_nan() || r == 0.0 => false,
                1.0 => true,
                _ => return Err(MAV_MISSION_INVALID_PARAM4),
            };
            let angle = f64::from(p1).to_radians();
            let angle_rad = if relative {
                if clockwise == Some(false) {
                    -angle
                } else {
                    angle
                }
            } else {
                wrap_pi(angle)
            } as f32;
            Command::ConditionYaw {
                angle_rad,
                rate_radps,
                relative,
                clockwise,
            }
        }
        cmd::NAV_DELAY => {
            non_positional_frame()?;
            if !p1.is_finite() || p1 < 0.0 {
                // -1 asks for a time of day (params 2-4): no clock indoors to wait for.
                return Err(MAV_MISSION_INVALID_PARAM1);
            }
            Command::Delay { time_s: p1 }
        }
        cmd::DO_SET_ROI_LOCATION => Command::RegionOfInterest {
            position: Some(position(false)?),
        },
        cmd::DO_SET_ROI_NONE => {
            non_positional_frame()?;
            Command::RegionOfInterest { position: None }
        }
        // Deprecated DO_SET_ROI: param1 is the ROI mode; 0 none, 3 location (waypoint,
        // target and the rest need a vehicle we do not have).
        cmd::DO_SET_ROI => match p1 {
            m if m == 0.0 || m.is_nan() => {
                non_positional_frame()?;
                Command::RegionOfInterest { position: None }
            }
            3.0 => Command::RegionOfInterest {
                position: Some(position(false)?),
            },
            _ => return Err(MAV_MISSION_INVALID_PARAM1),
        },
        _ => return Err(MAV_MISSION_UNSUPPORTED),
    };
    Ok(MissionItem {
        seq: raw.seq,
        command,
        autocontinue: raw.autocontinue,
    })
}

/// Decode a whole mission plan and check what needs the whole plan: each item's `seq` equals
/// its index (`INVALID_SEQUENCE`) and every `DO_JUMP` lands inside the plan (`INVALID_PARAM1`).
/// The error carries the seq of the offending item; every item is decoded before any `DO_JUMP`
/// target is checked.
pub fn decode_mission(items: &[RawItem]) -> Result<Vec<MissionItem>, (u16, MavMissionResult)> {
    let count = items.len();
    let out = items
        .iter()
        .enumerate()
        .map(|(index, raw)| {
            if usize::from(raw.seq) != index {
                return Err((raw.seq, MAV_MISSION_INVALID_SEQUENCE));
            }
            decode_item(raw).map_err(|r| (raw.seq, r))
        })
        .collect::<Result<Vec<_>, _>>()?;
    for item in &out {
        if let Command::DoJump { target_seq, .. } = item.command
            && usize::from(target_seq) >= count
        {
            return Err((item.seq, MAV_MISSION_INVALID_PARAM1));
        }
    }
    Ok(out)
}

impl MissionItem {
    /// The wire form of this item (a mission-type [`RawItem`]; `current` is set on seq 0).
    ///
    /// `decode_item(&item.to_raw())` gives the item back, up to the wire's resolution
    /// (1e-7 degrees, 0.1 mm, f32).
    pub fn to_raw(&self) -> RawItem {
        let nan = f32::NAN;
        let (command, params, pos) = match self.command {
            Command::Waypoint {
                position,
                hold_s,
                acceptance_radius_m,
                yaw_rad,
            } => (
                cmd::NAV_WAYPOINT,
                [
                    hold_s,
                    acceptance_radius_m.unwrap_or(0.0),
                    0.0,
                    yaw_rad.map_or(nan, f32::to_degrees),
                ],
                Some(position),
            ),
            Command::Takeoff { position } => {
                (cmd::NAV_TAKEOFF, [0.0, 0.0, 0.0, nan], Some(position))
            }
            Command::Land { position } => (cmd::NAV_LAND, [0.0, 0.0, 0.0, nan], Some(position)),
            Command::LoiterTime { position, time_s } => (
                cmd::NAV_LOITER_TIME,
                [time_s, 0.0, 0.0, 0.0],
                Some(position),
            ),
            Command::LoiterUnlimited { position } => {
                (cmd::NAV_LOITER_UNLIM, [0.0, 0.0, 0.0, nan], Some(position))
            }
            Command::ReturnToLaunch => (cmd::NAV_RETURN_TO_LAUNCH, [0.0; 4], None),
            Command::DoJump { target_seq, repeat } => (
                cmd::DO_JUMP,
                [f32::from(target_seq), f32::from(repeat), 0.0, 0.0],
                None,
            ),
            Command::ChangeSpeed { speed_mps } => {
                (cmd::DO_CHANGE_SPEED, [1.0, speed_mps, -1.0, 0.0], None)
            }
            Command::ConditionYaw {
                angle_rad,
                rate_radps,
                relative,
                clockwise,
            } => {
                let deg = f64::from(angle_rad).to_degrees();
                let (p1, p3) = if relative {
                    let dir = match clockwise {
                        Some(true) => 1.0,
                        Some(false) => -1.0,
                        None if deg < 0.0 => -1.0,
                        None => 0.0,
                    };
                    (deg.abs(), dir)
                } else {
                    let dir = match clockwise {
                        Some(true) => 1.0,
                        Some(false) => -1.0,
                        None => 0.0,
                    };
                    (deg.rem_euclid(360.0), dir)
                };
                (
                    cmd::CONDITION_YAW,
                    [
                        p1 as f32,
                        rate_radps.map_or(0.0, f32::to_degrees),
                        p3,
                        if relative { 1.0 } else { 0.0 },
                    ],
                    None,
                )
            }
            Command::Delay { time_s } => (cmd::NAV_DELAY, [time_s, -1.0, -1.0, -1.0], None),
            Command::RegionOfInterest { position: Some(p) } => {
                (cmd::DO_SET_ROI_LOCATION, [0.0; 4], Some(p))
            }
            Command::RegionOfInterest { position: None } => (cmd::DO_SET_ROI_NONE, [0.0; 4], None),
        };
        let (frame, x, y, z) = pos.map_or((FRAME_MISSION, 0, 0, 0.0), |p| p.encode());
        RawItem {
            seq: self.seq,
            frame,
            command,
            current: self.seq == 0,
            autocontinue: self.autocontinue,
            params,
            x,
            y,
            z,
            mission_type: MissionType::Mission,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::FRAC_PI_2;

    fn raw(frame: u8, command: u16, params: [f32; 4], x: i32, y: i32, z: f32) -> RawItem {
        RawItem {
            seq: 0,
            frame,
            command,
            current: true,
            autocontinue: true,
            params,
            x,
            y,
            z,
            mission_type: MissionType::Mission,
        }
    }

    fn wp(frame: u8, x: i32, y: i32, z: f32) -> RawItem {
        raw(frame, cmd::NAV_WAYPOINT, [0.0, 0.0, 0.0, f32::NAN], x, y, z)
    }

    #[test]
    fn qgc_frame_3_is_dege7() {
        let item = decode_item(&wp(3, 337_771_000, -843_980_000, 1.8)).expect("valid");
        let Command::Waypoint { position, .. } = item.command else {
            panic!("{item:?}")
        };
        let Position::Global {
            lat_deg,
            lon_deg,
            alt_m,
            alt,
        } = position
        else {
            panic!("{position:?}")
        };
        assert!((lat_deg - 33.7771).abs() < 1e-9);
        assert!((lon_deg + 84.398).abs() < 1e-9);
        assert!((alt_m - 1.8).abs() < 1e-6);
        assert_eq!(alt, AltitudeRef::RelativeHome);
        let ned = position.resolve(&GeoOrigin::default(), [5.0, 5.0, 0.0]);
        assert!(ned[0].abs() < 1e-6 && ned[1].abs() < 1e-6);
        assert!(
            (ned[2] + 1.8).abs() < 1e-6,
            "relative altitude is height above the floor"
        );
    }

    #[test]
    fn every_global_frame_reads_dege7() {
        let o = GeoOrigin::default();
        let (lat, lon, _) = o.to_global([1.0, -1.0, 0.0]);
        let (x, y) = ((lat * 1e7).round() as i32, (lon * 1e7).round() as i32);
        for frame in [0u8, 3, 5, 6, 10, 11] {
            let z = if matches!(frame, 0 | 5) { 291.5 } else { 1.5 };
            let item = decode_item(&wp(frame, x, y, z)).expect("valid");
            let Command::Waypoint { position, .. } = item.command else {
                panic!()
            };
            let ned = position.resolve(&o, [0.0; 3]);
            assert!((ned[0] - 1.0).abs() < 0.02, "frame {frame}: {ned:?}");
            assert!((ned[1] + 1.0).abs() < 0.02, "frame {frame}: {ned:?}");
            assert!((ned[2] + 1.5).abs() < 1e-4, "frame {frame}: {ned:?}");
        }
    }

    #[test]
    fn local_frames() {
        let ned = |r: RawItem| match decode_item(&r).expect("valid").command {
            Command::Waypoint { position, .. } => {
                position.resolve(&GeoOrigin::default(), [1.0, 2.0, -1.0])
            }
            c => panic!("{c:?}"),
        };
        assert_eq!(ned(wp(1, 10_000, -20_000, -1.5)), [1.0, -2.0, -1.5]);
        // ENU: x east, y north, z up.
        assert_eq!(ned(wp(4, 10_000, -20_000, 1.5)), [-2.0, 1.0, -1.5]);
        // Offset from the current position.
        assert_eq!(ned(wp(7, 5_000, 0, 0.5)), [1.5, 2.0, -0.5]);
    }

    #[test]
    fn lat_lon_zero_is_current_position() {
        let item = decode_item(&raw(3, cmd::NAV_TAKEOFF, [0.0; 4], 0, 0, 1.8)).expect("valid");
        assert_eq!(
            item.command,
            Command::Takeoff {
                position: Position::Current {
                    alt_m: f64::from(1.8f32),
                    alt: AltitudeRef::RelativeHome
                }
            }
        );
        let ned = match item.command {
            Command::Takeoff { position } => {
                position.resolve(&GeoOrigin::default(), [0.3, -0.2, 0.0])
            }
            _ => unreachable!(),
        };
        assert_eq!(ned[..2], [0.3, -0.2]);
    }

    #[test]
    fn waypoint_params() {
        let item = decode_item(&raw(1, 16, [2.0, 0.25, 0.0, 90.0], 0, 0, -1.8)).expect("valid");
        assert_eq!(
            item.command,
            Command::Waypoint {
                position: Position::Local {
                    ned_m: [0.0, 0.0, f64::from(-1.8f32)]
                },
                hold_s: 2.0,
                acceptance_radius_m: Some(0.25),
                yaw_rad: Some(FRAC_PI_2),
            }
        );
        let item =
            decode_item(&raw(1, 16, [f32::NAN, 0.0, 0.0, 270.0], 0, 0, -1.8)).expect("valid");
        let Command::Waypoint {
            hold_s,
            acceptance_radius_m,
            yaw_rad,
            ..
        } = item.command
        else {
            panic!()
        };
        assert_eq!((hold_s, acceptance_radius_m), (0.0, None));
        assert!(
            (yaw_rad.expect("yaw") + FRAC_PI_2).abs() < 1e-6,
            "270 deg wraps to -90"
        );
    }

    /// The NACK matrix: one bad field at a time gives its specific result.
    #[test]
    fn nack_for_each_bad_field() {
        use MavMissionResult::*;
        let good = wp(1, 0, 0, -1.0);
        let cases: Vec<(RawItem, MavMissionResult)> = vec![
            (RawItem { frame: 2, ..good }, MAV_MISSION_UNSUPPORTED_FRAME),
            (RawItem { frame: 8, ..good }, MAV_MISSION_UNSUPPORTED_FRAME),
            (RawItem { frame: 12, ..good }, MAV_MISSION_UNSUPPORTED_FRAME),
            (RawItem { frame: 99, ..good }, MAV_MISSION_UNSUPPORTED_FRAME),
            (
                RawItem {
                    command: 183,
                    ..good
                },
                MAV_MISSION_UNSUPPORTED,
            ),
            (
                RawItem {
                    command: 5001,
                    ..good
                },
                MAV_MISSION_UNSUPPORTED,
            ),
            (
                RawItem {
                    params: [-1.0, 0.0, 0.0, 0.0],
                    ..good
                },
                MAV_MISSION_INVALID_PARAM1,
            ),
            (
                RawItem {
                    params: [f32::INFINITY, 0.0, 0.0, 0.0],
                    ..good
                },
                MAV_MISSION_INVALID_PARAM1,
            ),
            (
                RawItem {
                    params: [0.0, -0.5, 0.0, 0.0],
                    ..good
                },
                MAV_MISSION_INVALID_PARAM2,
            ),
            (
                RawItem {
                    params: [0.0, 0.0, 0.0, f32::INFINITY],
                    ..good
                },
                MAV_MISSION_INVALID_PARAM4,
            ),
            (
                RawItem {
                    x: i32::MAX,
                    ..good
                },
                MAV_MISSION_INVALID_PARAM5_X,
            ),
            (
                RawItem {
                    y: i32::MAX,
                    ..good
                },
                MAV_MISSION_INVALID_PARAM6_Y,
            ),
            (
                RawItem {
                    z: f32::NAN,
                    ..good
                },
                MAV_MISSION_INVALID_PARAM7,
            ),
            (
                RawItem {
                    frame: 3,
                    x: 950_000_000,
                    y: 1,
                    ..good
                },
                MAV_MISSION_INVALID_PARAM5_X,
            ),
            (
                RawItem {
                    frame: 3,
                    x: 1,
                    y: 1_900_000_000,
                    ..good
                },
                MAV_MISSION_INVALID_PARAM6_Y,
            ),
            (
                RawItem {
                    mission_type: MissionType::Fence,
                    ..good
                },
                MAV_MISSION_INVALID,
            ),
            (
                raw(1, 19, [-3.0, 0.0, 0.0, 0.0], 0, 0, -1.0),
                MAV_MISSION_INVALID_PARAM1,
            ),
            (
                raw(2, 177, [1.5, 1.0, 0.0, 0.0], 0, 0, 0.0),
                MAV_MISSION_INVALID_PARAM1,
            ),
            (
                raw(2, 177, [0.0, 1.0, 0.0, 0.0], 0, 0, 0.0),
                MAV_MISSION_INVALID_PARAM1,
            ), // to itself
            (
                raw(2, 177, [1.0, -1.0, 0.0, 0.0], 0, 0, 0.0),
                MAV_MISSION_INVALID_PARAM2,
            ),
            (
                raw(2, 178, [2.0, 0.3, -1.0, 0.0], 0, 0, 0.0),
                MAV_MISSION_INVALID_PARAM1,
            ),
            (
                raw(2, 178, [1.0, 0.0, -1.0, 0.0], 0, 0, 0.0),
                MAV_MISSION_INVALID_PARAM2,
            ),
            (
                raw(2, 178, [1.0, 0.3, -1.0, 0.0], 0, 0, 0.0).with_frame(9),
                MAV_MISSION_UNSUPPORTED_FRAME,
            ),
            (
                raw(2, 115, [400.0, 0.0, 0.0, 0.0], 0, 0, 0.0),
                MAV_MISSION_INVALID_PARAM1,
            ),
            (
                raw(2, 115, [90.0, -5.0, 0.0, 0.0], 0, 0, 0.0),
                MAV_MISSION_INVALID_PARAM2,
            ),
            (
                raw(2, 115, [90.0, 5.0, 2.0, 0.0], 0, 0, 0.0),
                MAV_MISSION_INVALID_PARAM3,
            ),
            (
                raw(2, 115, [90.0, 5.0, 1.0, 3.0], 0, 0, 0.0),
                MAV_MISSION_INVALID_PARAM4,
            ),
        ];
        assert!(decode_item(&good).is_ok());
        for (item, want) in cases {
            assert_eq!(decode_item(&item), Err(want), "{item:?}");
        }
    }

    impl RawItem {
        fn with_frame(mut self, frame: u8) -> Self {
            self.frame = frame;
            self
        }
    }

    #[test]
    fn non_positional_commands() {
        let rtl = decode_item(&raw(2, 20, [0.0; 4], 0, 0, 0.0)).expect("valid");
        assert_eq!(rtl.command, Command::ReturnToLaunch);
        // pymavlink scripts send RTL in frame 3 with zeros: accepted, position ignored.
        assert!(decode_item(&raw(3, 20, [0.0; 4], 0, 0, 0.0)).is_ok());
        let speed = decode_item(&raw(2, 178, [1.0, 0.3, -1.0, 0.0], 0, 0, 0.0)).expect("valid");
        assert_eq!(speed.command, Command::ChangeSpeed { speed_mps: 0.3 });
        let yaw = decode_item(&raw(2, 115, [90.0, 10.0, -1.0, 1.0], 0, 0, 0.0)).expect("valid");
        let Command::ConditionYaw {
            angle_rad,
            rate_radps,
            relative,
            clockwise,
        } = yaw.command
        else {
            panic!()
        };
        assert!((angle_rad + FRAC_PI_2).abs() < 1e-6);
        assert!((rate_radps.expect("rate") - 10f32.to_radians()).abs() < 1e-6);
        assert!(relative);
        assert_eq!(clockwise, Some(false));
    }

    #[test]
    fn mission_level_checks() {
        let mut items = vec![
            MissionItem {
                seq: 0,
                command: Command::Takeoff {
                    position: Position::Current {
                        alt_m: 1.8,
                        alt: AltitudeRef::RelativeHome,
                    },
                },
                autocontinue: true,
            }
            .to_raw(),
            wp(1, 10_000, 10_000, -1.8),
            raw(2, 177, [1.0, 3.0, 0.0, 0.0], 0, 0, 0.0),
        ];
        items[1].seq = 1;
        items[2].seq = 2;
        assert_eq!(decode_mission(&items).map(|v| v.len()), Ok(3));
        items[2].params[0] = 3.0;
        assert_eq!(
            decode_mission(&items),
            Err((2, MavMissionResult::MAV_MISSION_INVALID_PARAM1))
        );
        items[2].params[0] = 1.0;
        items[1].seq = 5;
        assert_eq!(
            decode_mission(&items),
            Err((5, MavMissionResult::MAV_MISSION_INVALID_SEQUENCE))
        );
    }

    #[test]
    fn encode_decode_round_trip() {
        let commands = [
            Command::Waypoint {
                position: Position::Local {
                    ned_m: [1.0, -1.0, -1.8],
                },
                hold_s: 1.0,
                acceptance_radius_m: Some(0.25),
                yaw_rad: Some(-1.0),
            },
            Command::Waypoint {
                position: Position::Global {
                    lat_deg: 33.7771,
                    lon_deg: -84.398,
                    alt_m: 2.0,
                    alt: AltitudeRef::Terrain,
                },
                hold_s: 0.0,
                acceptance_radius_m: None,
                yaw_rad: None,
            },
            Command::Land {
                position: Position::Offset {
                    ned_m: [0.5, 0.0, 0.0],
                },
            },
            Command::LoiterTime {
                position: Position::Local {
                    ned_m: [0.0, 0.0, -1.0],
                },
                time_s: 5.0,
            },
            Command::LoiterUnlimited {
                position: Position::Current {
                    alt_m: 1.0,
                    alt: AltitudeRef::Amsl,
                },
            },
            Command::ReturnToLaunch,
            Command::DoJump {
                target_seq: 0,
                repeat: 2,
            },
            Command::ChangeSpeed { speed_mps: 0.4 },
            Command::ConditionYaw {
                angle_rad: -0.5,
                rate_radps: None,
                relative: false,
                clockwise: Some(true),
            },
        ];
        for (i, command) in commands.into_iter().enumerate() {
            let item = MissionItem {
                seq: i as u16 + 1,
                command,
                autocontinue: true,
            };
            let raw = item.to_raw();
            let back = decode_item(&raw).expect("valid");
            // Exact up to the wire's resolution: encoding again gives the same raw item.
            assert_eq!(back.to_raw(), raw, "{command:?}");
            assert_eq!(back.seq, item.seq);
        }
    }
}
