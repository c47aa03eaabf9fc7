//! Mission items (`missions`) to autopilot steps (`autopilot`), through the geodetic origin.

use autopilot::Step;
use missions::{Command, GeoOrigin, MissionItem, Position};

/// Converts a decoded mission to executable steps. `start_ned_m` is where the vehicle is now;
/// items whose position is "current" or an offset are resolved against the previous item's
/// target (the vehicle's position when that item starts), beginning at `start_ned_m`.
/// `takeoff_height_m` is used by a takeoff without an altitude.
pub fn to_steps(
    items: &[MissionItem],
    origin: &GeoOrigin,
    start_ned_m: [f64; 3],
    takeoff_height_m: f64,
) -> Vec<Step> {
    let mut at = start_ned_m;
    let mut steps = Vec::with_capacity(items.len());
    for item in items {
        let seq = item.seq;
        let resolve = |p: &Position, at: [f64; 3]| p.resolve(origin, at);
        let step = match &item.command {
            Command::Waypoint {
                position,
                hold_s,
                acceptance_radius_m,
                yaw_rad,
            } => {
                let target = resolve(position, at);
                at = target;
                Step::Waypoint {
                    seq,
                    target_ned_m: target,
                    acceptance_radius_m: acceptance_radius_m.map(f64::from),
                    hold_s: f64::from(*hold_s).max(0.0),
                    yaw_rad: yaw_rad.map(f64::from),
                }
            }
            Command::Takeoff { position } => {
                let target = resolve(position, at);
                let height_m = if -target[2] > 0.05 {
                    -target[2]
                } else {
                    takeoff_height_m
                };
                at = [at[0], at[1], -height_m];
                Step::Takeoff { seq, height_m }
            }
            Command::Land { position } => {
                let xy = match position {
                    Position::Current { .. } => None,
                    p => {
                        let t = resolve(p, at);
                        Some([t[0], t[1]])
                    }
                };
                if let Some([x, y]) = xy {
                    at = [x, y, 0.0];
                } else {
                    at[2] = 0.0;
                }
                Step::Land { seq, xy_ned_m: xy }
            }
            Command::LoiterTime { position, time_s } => {
                let target = resolve(position, at);
                at = target;
                Step::LoiterTime {
                    seq,
                    target_ned_m: target,
                    time_s: f64::from(*time_s).max(0.0),
                }
            }
            Command::LoiterUnlimited { position } => {
                let target = resolve(position, at);
                at = target;
                Step::LoiterUnlimited {
                    seq,
                    target_ned_m: target,
                }
            }
            Command::ReturnToLaunch => Step::ReturnToLaunch { seq },
            Command::DoJump { target_seq, repeat } => Step::Jump {
                seq,
                target_seq: *target_seq,
                repeat: *repeat,
            },
            Command::ChangeSpeed { speed_mps } => Step::ChangeSpeed {
                seq,
                speed_mps: f64::from(*speed_mps),
            },
            Command::ConditionYaw {
                angle_rad,
                relative,
                clockwise,
                ..
            } => {
                let angle = f64::from(*angle_rad);
                let angle = match (relative, clockwise) {
                    (true, Some(false)) => -angle.abs(),
                    _ => angle,
                };
                Step::Yaw {
                    seq,
                    angle_rad: angle,
                    relative: *relative,
                }
            }
            Command::Delay { time_s } => Step::LoiterTime {
                seq,
                target_ned_m: at,
                time_s: f64::from(*time_s).max(0.0),
            },
            Command::RegionOfInterest { position } => match position {
                Some(p) => {
                    let roi = resolve(p, at);
                    Step::Yaw {
                        seq,
                        angle_rad: (roi[1] - at[1]).atan2(roi[0] - at[0]),
                        relative: false,
                    }
                }
                // Nothing to clear: a zero turn relative to the current heading goes on at once.
                None => Step::Yaw {
                    seq,
                    angle_rad: 0.0,
                    relative: true,
                },
            },
        };
        steps.push(step);
    }
    steps
}

#[cfg(test)]
mod tests {
    use super::*;
    use missions::AltitudeRef;

    #[test]
    fn global_relative_waypoints_land_where_the_origin_says() {
        let origin = GeoOrigin::default();
        let (lat, lon, _) = origin.to_global([1.0, -1.0, -1.8]);
        let items = vec![
            MissionItem {
                seq: 0,
                command: Command::Takeoff {
                    position: Position::Current {
                        alt_m: 1.8,
                        alt: AltitudeRef::RelativeHome,
                    },
                },
                autocontinue: true,
            },
            MissionItem {
                seq: 1,
                command: Command::Waypoint {
                    position: Position::Global {
                        lat_deg: lat,
                        lon_deg: lon,
                        alt_m: 1.8,
                        alt: AltitudeRef::RelativeHome,
                    },
                    hold_s: 0.0,
                    acceptance_radius_m: None,
                    yaw_rad: None,
                },
                autocontinue: true,
            },
        ];
        let steps = to_steps(&items, &origin, [0.0; 3], 1.5);
        assert_eq!(
            steps[0],
            Step::Takeoff {
                seq: 0,
                height_m: 1.8
            }
        );
        let Step::Waypoint { target_ned_m, .. } = steps[1] else {
            panic!("{:?}", steps[1])
        };
        for (a, b) in target_ned_m.iter().zip([1.0, -1.0, -1.8]) {
            assert!((a - b).abs() < 1e-3, "{target_ned_m:?}");
        }
    }
}
