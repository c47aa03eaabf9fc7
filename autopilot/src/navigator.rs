//! The waypoint navigator: walks a mission's steps in order and says where the controllers
//! should take the blimp next. Pure: the pose and the time come in as arguments.

use std::time::Duration;

use crate::angle::{horizontal_distance_m, wrap_pi};

/// One executable mission step, in the room frame (local NED, metres). The binary converts
/// `missions` items into these; `seq` is the mission item's sequence number, reported back in
/// events.
#[derive(Clone, Debug, PartialEq)]
pub enum Step {
    /// Fly to a point; arrive within the acceptance radius, then hold there for `hold_s`.
    Waypoint {
        /// Mission sequence number.
        seq: u16,
        /// Target, local NED (z is down: height = -z).
        target_ned_m: [f64; 3],
        /// Acceptance radius; `None` uses the configured default.
        acceptance_radius_m: Option<f64>,
        /// Time to hold at the waypoint after arrival, s.
        hold_s: f64,
        /// Heading to hold while at the waypoint; `None` keeps the arrival heading.
        yaw_rad: Option<f64>,
    },
    /// Climb (or descend) to a height over the current position.
    Takeoff {
        /// Mission sequence number.
        seq: u16,
        /// Target height above the floor, m.
        height_m: f64,
    },
    /// Descend to the floor, over `xy_ned_m` or the current position.
    Land {
        /// Mission sequence number.
        seq: u16,
        /// Horizontal target, `None` for the current position.
        xy_ned_m: Option<[f64; 2]>,
    },
    /// Fly to a point and stay there for a time.
    LoiterTime {
        /// Mission sequence number.
        seq: u16,
        /// Target, local NED.
        target_ned_m: [f64; 3],
        /// Time to stay, s.
        time_s: f64,
    },
    /// Fly to a point and stay there until told otherwise.
    LoiterUnlimited {
        /// Mission sequence number.
        seq: u16,
        /// Target, local NED.
        target_ned_m: [f64; 3],
    },
    /// Fly back over the launch point (or rally point) and land.
    ReturnToLaunch {
        /// Mission sequence number.
        seq: u16,
    },
    /// Jump back to the step with sequence number `target_seq`, `repeat` times.
    Jump {
        /// Mission sequence number.
        seq: u16,
        /// Sequence number to jump to.
        target_seq: u16,
        /// How many times to jump (0 = never).
        repeat: u16,
    },
    /// Change the cruise speed.
    ChangeSpeed {
        /// Mission sequence number.
        seq: u16,
        /// New cruise speed, m/s.
        speed_mps: f64,
    },
    /// Turn to a heading before going on.
    Yaw {
        /// Mission sequence number.
        seq: u16,
        /// Heading (absolute) or heading change (relative), rad.
        angle_rad: f64,
        /// `angle_rad` is relative to the current heading.
        relative: bool,
    },
}

impl Step {
    /// The mission sequence number of this step.
    pub fn seq(&self) -> u16 {
        match self {
            Step::Waypoint { seq, .. }
            | Step::Takeoff { seq, .. }
            | Step::Land { seq, .. }
            | Step::LoiterTime { seq, .. }
            | Step::LoiterUnlimited { seq, .. }
            | Step::ReturnToLaunch { seq }
            | Step::Jump { seq, .. }
            | Step::ChangeSpeed { seq, .. }
            | Step::Yaw { seq, .. } => *seq,
        }
    }
}

/// Where the controllers should go now.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Target {
    /// Fly towards a point, facing it: along the leg from `from_ned_m` (line following), or
    /// straight at it where there is no leg.
    Travel {
        /// Target point, local NED.
        position_ned_m: [f64; 3],
        /// Start of the leg (the previous waypoint, or where the blimp was when the step
        /// began), local NED; `None` for no leg.
        from_ned_m: Option<[f64; 3]>,
        /// Start of the leg flown before this one when it ended where this one starts (the
        /// corner at `from_ned_m` is then a turn from that leg onto this one), local NED.
        before_ned_m: Option<[f64; 3]>,
    },
    /// Keep station at a point with a heading.
    Station {
        /// Point to keep, local NED.
        position_ned_m: [f64; 3],
        /// Heading to keep, rad; `None` keeps the current one.
        yaw_rad: Option<f64>,
    },
    /// Descend to the floor over a point.
    Descend {
        /// Horizontal point, local NED.
        xy_ned_m: [f64; 2],
    },
}

/// What the navigator reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NavEvent {
    /// The current item changed to this sequence number.
    Current(u16),
    /// This item was reached (MAVLink MISSION_ITEM_REACHED).
    Reached(u16),
    /// Every step is done; the blimp keeps station at the last target (or has landed).
    Complete,
}

/// Navigator settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NavSettings {
    /// Default acceptance radius, m.
    pub acceptance_radius_m: f64,
    /// Height tolerance for takeoff arrival, m.
    pub height_tolerance_m: f64,
    /// Heading tolerance for CONDITION_YAW, rad.
    pub yaw_tolerance_rad: f64,
    /// Height under which the blimp counts as landed, m.
    pub landed_height_m: f64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    /// Not started yet (emit Current on first update).
    Start,
    /// Moving to the step's target.
    Approach,
    /// Arrived at this time; waiting out a hold.
    Holding { since: Duration },
    /// Turning to a heading.
    Turning { yaw_rad: f64 },
    /// Everything done.
    Done,
}

/// Walks a list of steps. Current pose in, [`Target`] and [`NavEvent`]s out.
#[derive(Clone, Debug)]
pub struct Navigator {
    steps: Vec<Step>,
    index: usize,
    phase: Phase,
    jumps_done: Vec<u16>,
    last_target: Option<Target>,
    /// Start of the current step's leg.
    leg_start_ned_m: Option<[f64; 3]>,
    /// Start of the leg before the current one, when it ended where the current one starts.
    before_ned_m: Option<[f64; 3]>,
    /// The last leg travelled, `(from, to)`, local NED.
    last_leg: Option<([f64; 3], [f64; 3])>,
    /// The next leg starts where the blimp is, not at the previous target (after a jump in
    /// the mission by DO_SET_MISSION_CURRENT).
    leg_from_pose: bool,
    home_ned_m: [f64; 3],
    cruise_speed_mps: Option<f64>,
    settings: NavSettings,
}

/// The pose the navigator needs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct NavPose {
    /// Position, local NED, m.
    pub position_ned_m: [f64; 3],
    /// Heading, rad.
    pub yaw_rad: f64,
}

impl Navigator {
    /// A navigator over `steps`, starting at the first one. `home_ned_m` is where
    /// RETURN_TO_LAUNCH goes.
    pub fn new(steps: Vec<Step>, home_ned_m: [f64; 3], settings: NavSettings) -> Self {
        let n = steps.len();
        Self {
            steps,
            index: 0,
            phase: Phase::Start,
            jumps_done: vec![0; n],
            last_target: None,
            leg_start_ned_m: None,
            before_ned_m: None,
            last_leg: None,
            leg_from_pose: false,
            home_ned_m,
            cruise_speed_mps: None,
            settings,
        }
    }

    /// Index of the current step (into the step list), `None` once complete.
    pub fn current_index(&self) -> Option<usize> {
        (self.phase != Phase::Done && self.index < self.steps.len()).then_some(self.index)
    }

    /// Sequence number of the current item, `None` once complete.
    pub fn current_seq(&self) -> Option<u16> {
        self.current_index().map(|i| self.steps[i].seq())
    }

    /// Cruise speed set by the mission (DO_CHANGE_SPEED), if any.
    pub fn cruise_speed_mps(&self) -> Option<f64> {
        self.cruise_speed_mps
    }

    /// All steps are done.
    pub fn is_complete(&self) -> bool {
        self.phase == Phase::Done
    }

    /// Moves to the step whose sequence number is `seq` (MAV_CMD_DO_SET_MISSION_CURRENT).
    /// Returns false if no step has that number. Jump counters are reset, as in PX4.
    pub fn set_current(&mut self, seq: u16) -> bool {
        match self.steps.iter().position(|s| s.seq() == seq) {
            Some(i) => {
                self.index = i;
                self.phase = Phase::Start;
                self.leg_from_pose = true;
                self.jumps_done.iter_mut().for_each(|j| *j = 0);
                true
            }
            None => false,
        }
    }

    /// One navigation update.
    pub fn update(&mut self, now: Duration, pose: NavPose, events: &mut Vec<NavEvent>) -> Target {
        // Bounded so a mission of nothing but jumps cannot loop forever.
        for _ in 0..(self.steps.len() * 2 + 4) {
            if self.phase == Phase::Done || self.index >= self.steps.len() {
                if self.phase != Phase::Done {
                    self.phase = Phase::Done;
                    events.push(NavEvent::Complete);
                }
                return self.last_target.unwrap_or(Target::Station {
                    position_ned_m: pose.position_ned_m,
                    yaw_rad: Some(pose.yaw_rad),
                });
            }
            if self.phase == Phase::Start {
                self.phase = Phase::Approach;
                let start = self.leg_start(pose);
                self.before_ned_m = self
                    .last_leg
                    .filter(|(_, to)| horizontal_distance_m(*to, start) < 1e-6)
                    .map(|(from, _)| from);
                self.leg_start_ned_m = Some(start);
                events.push(NavEvent::Current(self.steps[self.index].seq()));
            }
            match self.step_once(now, pose, events) {
                Some(target) => {
                    self.last_leg = match target {
                        Target::Travel {
                            position_ned_m,
                            from_ned_m: Some(from),
                            ..
                        } => Some((from, position_ned_m)),
                        Target::Travel { .. } => None,
                        _ => self.last_leg,
                    };
                    self.last_target = Some(match target {
                        Target::Travel { position_ned_m, .. } => Target::Station {
                            position_ned_m,
                            yaw_rad: None,
                        },
                        t => t,
                    });
                    return target;
                }
                None => continue,
            }
        }
        self.last_target.unwrap_or(Target::Station {
            position_ned_m: pose.position_ned_m,
            yaw_rad: Some(pose.yaw_rad),
        })
    }

    /// Where the leg of the step now starting begins: the previous target, or the blimp's
    /// position for a return, after DO_SET_MISSION_CURRENT and at the start.
    fn leg_start(&mut self, pose: NavPose) -> [f64; 3] {
        let from_pose = std::mem::take(&mut self.leg_from_pose)
            || matches!(self.steps[self.index], Step::ReturnToLaunch { .. });
        match self.last_target {
            Some(Target::Station { position_ned_m, .. }) if !from_pose => position_ned_m,
            Some(Target::Descend { xy_ned_m }) if !from_pose => {
                [xy_ned_m[0], xy_ned_m[1], pose.position_ned_m[2]]
            }
            _ => pose.position_ned_m,
        }
    }

    fn travel(&self, position_ned_m: [f64; 3]) -> Target {
        Target::Travel {
            position_ned_m,
            from_ned_m: self.leg_start_ned_m,
            before_ned_m: self.before_ned_m,
        }
    }

    fn advance(&mut self, events: &mut Vec<NavEvent>, reached: bool) {
        if reached {
            events.push(NavEvent::Reached(self.steps[self.index].seq()));
        }
        self.index += 1;
        self.phase = Phase::Start;
    }

    /// Executes the current step; `None` means "moved on, evaluate the next step now".
    fn step_once(
        &mut self,
        now: Duration,
        pose: NavPose,
        events: &mut Vec<NavEvent>,
    ) -> Option<Target> {
        let s = self.settings;
        let step = self.steps[self.index].clone();
        match step {
            Step::Waypoint {
                target_ned_m,
                acceptance_radius_m,
                hold_s,
                yaw_rad,
                ..
            } => {
                let radius = acceptance_radius_m
                    .filter(|r| *r > 0.0)
                    .unwrap_or(s.acceptance_radius_m);
                self.arrive_and_hold(
                    now,
                    pose,
                    target_ned_m,
                    radius,
                    Some(hold_s),
                    yaw_rad,
                    events,
                )
            }
            Step::LoiterTime {
                target_ned_m,
                time_s,
                ..
            } => self.arrive_and_hold(
                now,
                pose,
                target_ned_m,
                s.acceptance_radius_m,
                Some(time_s),
                None,
                events,
            ),
            Step::LoiterUnlimited { target_ned_m, .. } => self.arrive_and_hold(
                now,
                pose,
                target_ned_m,
                s.acceptance_radius_m,
                None,
                None,
                events,
            ),
            Step::Takeoff { height_m, .. } => {
                let xy = match self.last_target {
                    Some(Target::Station { position_ned_m, .. }) => {
                        [position_ned_m[0], position_ned_m[1]]
                    }
                    _ => [pose.position_ned_m[0], pose.position_ned_m[1]],
                };
                let target = [xy[0], xy[1], -height_m];
                if (-pose.position_ned_m[2] - height_m).abs() <= s.height_tolerance_m {
                    self.last_target = Some(Target::Station {
                        position_ned_m: target,
                        yaw_rad: Some(pose.yaw_rad),
                    });
                    self.advance(events, true);
                    return None;
                }
                Some(Target::Station {
                    position_ned_m: target,
                    yaw_rad: None,
                })
            }
            Step::Land { xy_ned_m, .. } => {
                let xy = xy_ned_m.unwrap_or([pose.position_ned_m[0], pose.position_ned_m[1]]);
                self.land_at(pose, xy, events)
            }
            Step::ReturnToLaunch { .. } => {
                let home = [self.home_ned_m[0], self.home_ned_m[1]];
                let dist = horizontal_distance_m(pose.position_ned_m, [home[0], home[1], 0.0]);
                if dist > s.acceptance_radius_m && matches!(self.phase, Phase::Approach) {
                    let z = pose.position_ned_m[2];
                    return Some(self.travel([home[0], home[1], z]));
                }
                self.phase = Phase::Holding { since: now };
                self.land_at(pose, home, events)
            }
            Step::Jump {
                target_seq, repeat, ..
            } => {
                let i = self.index;
                if self.jumps_done[i] < repeat
                    && let Some(t) = self.steps.iter().position(|st| st.seq() == target_seq)
                {
                    self.jumps_done[i] += 1;
                    // Re-arm the counters of jumps inside the repeated span (nested loops).
                    for j in (t..i).filter(|j| matches!(self.steps[*j], Step::Jump { .. })) {
                        self.jumps_done[j] = 0;
                    }
                    self.index = t;
                    self.phase = Phase::Start;
                    return None;
                }
                self.advance(events, false);
                None
            }
            Step::ChangeSpeed { speed_mps, .. } => {
                self.cruise_speed_mps = (speed_mps > 0.0).then_some(speed_mps);
                self.advance(events, false);
                None
            }
            Step::Yaw {
                angle_rad,
                relative,
                ..
            } => {
                let yaw = match self.phase {
                    Phase::Turning { yaw_rad } => yaw_rad,
                    _ => {
                        let y = if relative {
                            wrap_pi(pose.yaw_rad + angle_rad)
                        } else {
                            wrap_pi(angle_rad)
                        };
                        self.phase = Phase::Turning { yaw_rad: y };
                        y
                    }
                };
                if wrap_pi(pose.yaw_rad - yaw).abs() <= s.yaw_tolerance_rad {
                    self.advance(events, true);
                    return None;
                }
                let position = match self.last_target {
                    Some(Target::Station { position_ned_m, .. }) => position_ned_m,
                    _ => pose.position_ned_m,
                };
                Some(Target::Station {
                    position_ned_m: position,
                    yaw_rad: Some(yaw),
                })
            }
        }
    }

    #[allow(clippy::too_many_arguments)] // the hold point, its radius, time and heading, and the event sink
    fn arrive_and_hold(
        &mut self,
        now: Duration,
        pose: NavPose,
        target: [f64; 3],
        radius_m: f64,
        hold_s: Option<f64>,
        yaw_rad: Option<f64>,
        events: &mut Vec<NavEvent>,
    ) -> Option<Target> {
        match self.phase {
            Phase::Approach => {
                if horizontal_distance_m(pose.position_ned_m, target) <= radius_m {
                    events.push(NavEvent::Reached(self.steps[self.index].seq()));
                    match hold_s {
                        Some(h) if h <= 0.0 => {
                            // The next leg starts here.
                            self.last_target = Some(Target::Station {
                                position_ned_m: target,
                                yaw_rad: None,
                            });
                            self.index += 1;
                            self.phase = Phase::Start;
                            return None;
                        }
                        _ => self.phase = Phase::Holding { since: now },
                    }
                    Some(Target::Station {
                        position_ned_m: target,
                        yaw_rad: yaw_rad.or(Some(pose.yaw_rad)),
                    })
                } else {
                    Some(self.travel(target))
                }
            }
            Phase::Holding { since } => {
                if let Some(h) = hold_s
                    && now.saturating_sub(since).as_secs_f64() >= h
                {
                    self.index += 1;
                    self.phase = Phase::Start;
                    return None;
                }
                let held = match self.last_target {
                    Some(Target::Station {
                        yaw_rad: Some(y), ..
                    }) => Some(y),
                    _ => yaw_rad,
                };
                Some(Target::Station {
                    position_ned_m: target,
                    yaw_rad: yaw_rad.or(held),
                })
            }
            _ => Some(self.travel(target)),
        }
    }

    fn land_at(
        &mut self,
        pose: NavPose,
        xy: [f64; 2],
        events: &mut Vec<NavEvent>,
    ) -> Option<Target> {
        if -pose.position_ned_m[2] <= self.settings.landed_height_m {
            self.last_target = Some(Target::Descend { xy_ned_m: xy });
            self.advance(events, true);
            return None;
        }
        Some(Target::Descend { xy_ned_m: xy })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> NavSettings {
        NavSettings {
            acceptance_radius_m: 0.25,
            height_tolerance_m: 0.1,
            yaw_tolerance_rad: 0.1,
            landed_height_m: 0.1,
        }
    }

    fn wp(seq: u16, x: f64, y: f64) -> Step {
        Step::Waypoint {
            seq,
            target_ned_m: [x, y, -1.8],
            acceptance_radius_m: None,
            hold_s: 0.0,
            yaw_rad: None,
        }
    }

    fn pose(x: f64, y: f64) -> NavPose {
        NavPose {
            position_ned_m: [x, y, -1.8],
            yaw_rad: 0.0,
        }
    }

    #[test]
    fn waypoints_are_reached_in_order() {
        let mut nav = Navigator::new(vec![wp(0, 1.0, 0.0), wp(1, 1.0, 1.0)], [0.0; 3], settings());
        let mut ev = Vec::new();
        let t = nav.update(Duration::ZERO, pose(0.0, 0.0), &mut ev);
        // The first leg starts where the blimp is.
        assert_eq!(
            t,
            Target::Travel {
                position_ned_m: [1.0, 0.0, -1.8],
                from_ned_m: Some([0.0, 0.0, -1.8]),
                before_ned_m: None,
            }
        );
        assert_eq!(ev, vec![NavEvent::Current(0)]);
        ev.clear();
        // Inside the 0.25 m radius of item 0.
        let t = nav.update(Duration::from_secs(1), pose(0.8, 0.0), &mut ev);
        assert_eq!(ev, vec![NavEvent::Reached(0), NavEvent::Current(1)]);
        // The next leg starts at the waypoint just reached, not where the blimp was, and
        // follows the first leg there (a corner).
        assert_eq!(
            t,
            Target::Travel {
                position_ned_m: [1.0, 1.0, -1.8],
                from_ned_m: Some([1.0, 0.0, -1.8]),
                before_ned_m: Some([0.0, 0.0, -1.8]),
            }
        );
        ev.clear();
        nav.update(Duration::from_secs(2), pose(1.0, 0.9), &mut ev);
        assert_eq!(ev, vec![NavEvent::Reached(1), NavEvent::Complete]);
        assert!(nav.is_complete());
        assert_eq!(nav.current_seq(), None);
    }

    #[test]
    fn per_item_acceptance_radius_and_hold_time() {
        let step = Step::Waypoint {
            seq: 0,
            target_ned_m: [1.0, 0.0, -1.8],
            acceptance_radius_m: Some(0.05),
            hold_s: 2.0,
            yaw_rad: None,
        };
        let mut nav = Navigator::new(vec![step, wp(1, 5.0, 5.0)], [0.0; 3], settings());
        let mut ev = Vec::new();
        nav.update(Duration::ZERO, pose(0.9, 0.0), &mut ev);
        assert!(
            !ev.contains(&NavEvent::Reached(0)),
            "0.1 m away is outside a 0.05 m radius"
        );
        nav.update(Duration::from_secs(1), pose(0.97, 0.0), &mut ev);
        assert!(ev.contains(&NavEvent::Reached(0)));
        ev.clear();
        let t = nav.update(Duration::from_millis(2500), pose(0.97, 0.0), &mut ev);
        assert!(matches!(t, Target::Station { .. }), "still holding: {t:?}");
        assert!(ev.is_empty());
        nav.update(Duration::from_millis(3100), pose(0.97, 0.0), &mut ev);
        assert_eq!(ev, vec![NavEvent::Current(1)]);
    }

    #[test]
    fn jump_repeats_laps() {
        let steps = vec![
            wp(0, 1.0, 0.0),
            wp(1, 0.0, 0.0),
            Step::Jump {
                seq: 2,
                target_seq: 0,
                repeat: 2,
            },
        ];
        let mut nav = Navigator::new(steps, [0.0; 3], settings());
        let mut ev = Vec::new();
        let mut reached = Vec::new();
        let mut t = Duration::ZERO;
        for _ in 0..20 {
            t += Duration::from_secs(1);
            let target = nav.update(t, pose(0.0, 0.0), &mut ev);
            // Teleport onto whatever the target is.
            let p = match target {
                Target::Travel { position_ned_m, .. } | Target::Station { position_ned_m, .. } => {
                    position_ned_m
                }
                Target::Descend { .. } => unreachable!(),
            };
            nav.update(t, pose(p[0], p[1]), &mut ev);
            reached.extend(ev.drain(..).filter_map(|e| match e {
                NavEvent::Reached(s) => Some(s),
                _ => None,
            }));
            if nav.is_complete() {
                break;
            }
        }
        assert_eq!(reached, vec![0, 1, 0, 1, 0, 1]);
    }

    #[test]
    fn takeoff_then_land() {
        let steps = vec![
            Step::Takeoff {
                seq: 0,
                height_m: 1.0,
            },
            Step::Land {
                seq: 1,
                xy_ned_m: None,
            },
        ];
        let mut nav = Navigator::new(steps, [0.0; 3], settings());
        let mut ev = Vec::new();
        let ground = NavPose {
            position_ned_m: [0.2, 0.3, 0.0],
            yaw_rad: 0.0,
        };
        let t = nav.update(Duration::ZERO, ground, &mut ev);
        assert_eq!(
            t,
            Target::Station {
                position_ned_m: [0.2, 0.3, -1.0],
                yaw_rad: None
            }
        );
        let up = NavPose {
            position_ned_m: [0.2, 0.3, -0.95],
            yaw_rad: 0.0,
        };
        let t = nav.update(Duration::from_secs(5), up, &mut ev);
        assert_eq!(
            t,
            Target::Descend {
                xy_ned_m: [0.2, 0.3]
            }
        );
        nav.update(Duration::from_secs(9), ground, &mut ev);
        assert_eq!(
            ev,
            vec![
                NavEvent::Current(0),
                NavEvent::Reached(0),
                NavEvent::Current(1),
                NavEvent::Reached(1),
                NavEvent::Complete
            ]
        );
    }

    #[test]
    fn a_mission_of_only_jumps_terminates() {
        let steps = vec![Step::Jump {
            seq: 0,
            target_seq: 0,
            repeat: u16::MAX,
        }];
        let mut nav = Navigator::new(steps, [0.0; 3], settings());
        let mut ev = Vec::new();
        for i in 0..10 {
            nav.update(Duration::from_secs(i), pose(0.0, 0.0), &mut ev);
        }
    }

    #[test]
    fn legs_after_a_jump_a_set_current_and_for_a_return() {
        let steps = vec![
            wp(0, 1.0, 0.0),
            wp(1, 1.0, 1.0),
            Step::Jump {
                seq: 2,
                target_seq: 0,
                repeat: 1,
            },
            Step::ReturnToLaunch { seq: 3 },
        ];
        let mut nav = Navigator::new(steps, [0.0; 3], settings());
        let mut ev = Vec::new();
        let from = |t: Target| match t {
            Target::Travel { from_ned_m, .. } => from_ned_m,
            other => panic!("not travelling: {other:?}"),
        };
        nav.update(Duration::ZERO, pose(0.0, 0.0), &mut ev);
        nav.update(Duration::from_secs(1), pose(1.0, 0.0), &mut ev);
        // Item 1 reached: the jump leads back to item 0 along the leg from item 1.
        let t = nav.update(Duration::from_secs(2), pose(1.0, 1.0), &mut ev);
        assert_eq!(from(t), Some([1.0, 1.0, -1.8]));
        // A jump in the mission from outside: the leg starts where the blimp is.
        assert!(nav.set_current(1));
        let t = nav.update(Duration::from_secs(3), pose(0.3, -0.4), &mut ev);
        assert_eq!(from(t), Some([0.3, -0.4, -1.8]));
        // (set_current re-armed the jump: one more lap.)
        nav.update(Duration::from_secs(4), pose(1.0, 1.0), &mut ev);
        nav.update(Duration::from_secs(5), pose(1.0, 0.0), &mut ev);
        // The return starts where the blimp is when it begins, not at the last waypoint.
        let t = nav.update(Duration::from_secs(6), pose(1.1, 0.9), &mut ev);
        assert_eq!(nav.current_seq(), Some(3));
        assert_eq!(from(t), Some([1.1, 0.9, -1.8]));
    }

    #[test]
    fn set_current_moves_and_rejects_unknown() {
        let mut nav = Navigator::new(vec![wp(0, 1.0, 0.0), wp(1, 2.0, 0.0)], [0.0; 3], settings());
        assert!(nav.set_current(1));
        assert!(!nav.set_current(7));
        let mut ev = Vec::new();
        nav.update(Duration::ZERO, pose(0.0, 0.0), &mut ev);
        assert_eq!(ev, vec![NavEvent::Current(1)]);
    }
}
