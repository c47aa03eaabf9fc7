//! The autopilot: modes, the paper's three PID controllers (distance -> forward force,
//! height -> vertical force, heading -> yaw torque) and the mixer, one [`Autopilot::update`]
//! per control step.

use std::f64::consts::{FRAC_PI_2, PI};
use std::time::Duration;

use crate::angle::{bearing_rad, horizontal_distance_m, wrap_pi};
use crate::config::{AutopilotConfig, Steering};
use crate::guidance::Leg;
use crate::mixer::{MixerOutput, Wrench, mix};
use crate::navigator::{NavEvent, NavPose, NavSettings, Navigator, Step, Target};
use crate::pid::{Pid, PidOutput};

/// The pose estimate the autopilot flies on (local NED). Owned here so that `autopilot` never
/// depends on where the estimate comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PoseEstimate {
    /// Position, local NED, m (z down: height = -z).
    pub position_ned_m: [f64; 3],
    /// Velocity, local NED, m/s.
    pub velocity_ned_mps: [f64; 3],
    /// Heading (yaw), rad in (-pi, pi].
    pub yaw_rad: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate_radps: f64,
}

impl PoseEstimate {
    /// Height above the floor, m.
    pub fn height_m(&self) -> f64 {
        -self.position_ned_m[2]
    }

    fn nav(&self) -> NavPose {
        NavPose {
            position_ned_m: self.position_ned_m,
            yaw_rad: self.yaw_rad,
        }
    }
}

/// Flight modes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Mode {
    /// Keep position, height and heading.
    Hold,
    /// Fly the mission.
    Auto,
    /// Fly to a setpoint given from outside (DO_REPOSITION, SET_POSITION_TARGET_LOCAL_NED).
    Guided,
    /// Fly home and land.
    Return,
    /// Land where it is.
    Land,
}

/// Why a request was refused.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// AUTO needs a mission.
    #[error("no mission to fly")]
    NoMission,
    /// GUIDED needs a setpoint.
    #[error("guided mode needs a setpoint first")]
    NoSetpoint,
    /// The mission has no item with this sequence number.
    #[error("mission has no item {0}")]
    NoSuchItem(u16),
}

/// Events of one update, for MAVLink (MISSION_CURRENT, MISSION_ITEM_REACHED, STATUSTEXT).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Event {
    /// The current mission item changed.
    CurrentItem(u16),
    /// A mission item was reached.
    ItemReached(u16),
    /// The mission is complete; the autopilot switched to `Hold` (or landed and disarmed).
    MissionComplete,
    /// The mode changed (by itself, e.g. at the end of a mission).
    ModeChanged(Mode),
    /// Landed and disarmed.
    Landed,
}

/// One step's result.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ControlOutput {
    /// Motor commands `[left forward, right forward, vertical 1, vertical 2]`, each in [-1, 1].
    pub controls: [f32; 4],
    /// What the controllers asked for.
    pub demand: Wrench,
    /// What the mixer delivered.
    pub achieved: Wrench,
    /// Current target, `None` while disarmed.
    pub target: Option<Target>,
    /// Distance PID terms.
    pub distance_terms: PidOutput,
    /// Height PID terms.
    pub height_terms: PidOutput,
    /// Heading PID terms.
    pub heading_terms: PidOutput,
    /// Events of this step.
    pub events: Vec<Event>,
}

/// The autopilot state machine. Pure: no I/O, no clock; `now` comes in with every update.
#[derive(Clone, Debug)]
pub struct Autopilot {
    config: AutopilotConfig,
    armed: bool,
    mode: Mode,
    mission: Vec<Step>,
    navigator: Navigator,
    return_nav: Option<Navigator>,
    station: Option<Target>,
    guided: Option<Target>,
    land_height_sp_m: Option<f64>,
    descend_since: Option<Duration>,
    descending: bool,
    home_ned_m: [f64; 3],
    rally_ned_m: Vec<[f64; 3]>,
    speed_override_mps: Option<f64>,
    distance: Pid,
    height: Pid,
    heading: Pid,
    last_now: Option<Duration>,
    last_mix: MixerOutput,
    governor_limited: bool,
    keeper: Option<Keeper>,
    corner: Corner,
    /// The horizontal velocity low-passed for the drift correction of line following, NED,
    /// m/s; `None` until the first armed update.
    drift_velocity_ned_mps: Option<[f64; 2]>,
    paused: bool,
    horizontal_inhibit: bool,
}

impl Autopilot {
    /// A disarmed autopilot in `Hold` with no mission; home at the origin.
    pub fn new(config: AutopilotConfig) -> Self {
        let nav = Navigator::new(Vec::new(), [0.0; 3], nav_settings(&config));
        Self {
            distance: Pid::new(config.distance),
            height: Pid::new(config.height),
            heading: Pid::new(config.heading),
            config,
            armed: false,
            mode: Mode::Hold,
            mission: Vec::new(),
            navigator: nav,
            return_nav: None,
            station: None,
            guided: None,
            land_height_sp_m: None,
            descend_since: None,
            descending: false,
            home_ned_m: [0.0; 3],
            rally_ned_m: Vec::new(),
            speed_override_mps: None,
            last_now: None,
            last_mix: MixerOutput::default(),
            governor_limited: false,
            keeper: None,
            corner: Corner::default(),
            drift_velocity_ned_mps: None,
            paused: false,
            horizontal_inhibit: false,
        }
    }

    /// The configuration in use.
    pub fn config(&self) -> &AutopilotConfig {
        &self.config
    }

    /// Applies a new configuration live (gains take effect at the next update).
    pub fn set_config(&mut self, config: AutopilotConfig) {
        self.distance.set_config(config.distance);
        self.height.set_config(config.height);
        self.heading.set_config(config.heading);
        self.config = config;
    }

    /// Armed (motors live).
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// Current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Where RETURN goes, local NED.
    pub fn home_ned_m(&self) -> [f64; 3] {
        self.home_ned_m
    }

    /// Sets home (the launch point, or a rally point).
    pub fn set_home(&mut self, home_ned_m: [f64; 3]) {
        self.home_ned_m = home_ned_m;
        self.rebuild_navigator();
    }

    /// Rally points: RETURN goes to the nearest of these and home.
    pub fn set_rally_points(&mut self, points_ned_m: Vec<[f64; 3]>) {
        self.rally_ned_m = points_ned_m;
    }

    /// Where RETURN would go from `position_ned_m`: the nearest rally point or home.
    pub fn return_target(&self, position_ned_m: [f64; 3]) -> [f64; 3] {
        let mut best = self.home_ned_m;
        let mut best_d = horizontal_distance_m(position_ned_m, best);
        for r in &self.rally_ned_m {
            let d = horizontal_distance_m(position_ned_m, *r);
            if d < best_d {
                best = *r;
                best_d = d;
            }
        }
        best
    }

    /// The current mission item, `None` without a mission or after its end.
    pub fn current_item(&self) -> Option<u16> {
        self.navigator.current_seq()
    }

    /// The positions the mission flies to, in order (for plots).
    pub fn mission_waypoints(&self) -> Vec<[f64; 3]> {
        self.mission
            .iter()
            .filter_map(|s| match s {
                Step::Waypoint { target_ned_m, .. }
                | Step::LoiterTime { target_ned_m, .. }
                | Step::LoiterUnlimited { target_ned_m, .. } => Some(*target_ned_m),
                _ => None,
            })
            .collect()
    }

    /// Number of steps in the mission.
    pub fn mission_len(&self) -> usize {
        self.mission.len()
    }

    /// Replaces the mission. The navigator restarts at its first item; if in `Auto`, the new
    /// mission is flown from its start.
    pub fn set_mission(&mut self, steps: Vec<Step>) {
        self.mission = steps;
        self.rebuild_navigator();
        if self.mode == Mode::Auto && self.mission.is_empty() {
            self.enter(Mode::Hold, None);
        }
    }

    /// Arms the motors. Entering the current mode afresh (hold captures the current pose).
    pub fn arm(&mut self, pose: &PoseEstimate) {
        if !self.armed {
            self.armed = true;
            self.reset_loops();
            let mode = self.mode;
            self.capture_station(pose);
            if mode == Mode::Land {
                self.land_height_sp_m = Some(pose.height_m());
            }
        }
    }

    /// Disarms: all motors stop at the next update.
    pub fn disarm(&mut self) {
        self.armed = false;
        self.reset_loops();
    }

    /// Pauses (true) or resumes (false) the mission (MAV_CMD_DO_PAUSE_CONTINUE): while paused
    /// the blimp keeps station where it is.
    pub fn set_paused(&mut self, paused: bool, pose: &PoseEstimate) {
        if paused && !self.paused {
            self.capture_station(pose);
        }
        self.paused = paused;
    }

    /// Stops horizontal thrust (forward force zero, heading held) while keeping height: the
    /// localization failsafe, when the position is unknown.
    pub fn set_horizontal_inhibit(&mut self, inhibit: bool) {
        self.horizontal_inhibit = inhibit;
    }

    /// Horizontal thrust is inhibited.
    pub fn horizontal_inhibit(&self) -> bool {
        self.horizontal_inhibit
    }

    /// Paused by DO_PAUSE_CONTINUE.
    pub fn paused(&self) -> bool {
        self.paused
    }

    /// Overrides the cruise speed (MAV_CMD_DO_CHANGE_SPEED); `None` restores the default.
    pub fn set_speed(&mut self, speed_mps: Option<f64>) {
        self.speed_override_mps = speed_mps.filter(|s| *s > 0.0);
    }

    /// Effective cruise speed, m/s.
    pub fn cruise_speed_mps(&self) -> f64 {
        self.speed_override_mps
            .or(self.navigator.cruise_speed_mps())
            .unwrap_or(self.config.guidance.cruise_speed_mps)
    }

    /// Starts the mission at its first item (MAV_CMD_MISSION_START) in `Auto`.
    pub fn start_mission(&mut self, first_seq: Option<u16>) -> Result<(), Refusal> {
        if self.mission.is_empty() {
            return Err(Refusal::NoMission);
        }
        self.rebuild_navigator();
        if let Some(seq) = first_seq {
            self.set_current_item(seq)?;
        }
        self.paused = false;
        self.enter(Mode::Auto, None);
        Ok(())
    }

    /// Sets the current mission item (MAV_CMD_DO_SET_MISSION_CURRENT).
    pub fn set_current_item(&mut self, seq: u16) -> Result<(), Refusal> {
        if self.navigator.set_current(seq) {
            Ok(())
        } else {
            Err(Refusal::NoSuchItem(seq))
        }
    }

    /// Gives a guided setpoint (local NED) and switches to `Guided`.
    pub fn set_guided_target(&mut self, position_ned_m: [f64; 3], yaw_rad: Option<f64>) {
        self.guided = Some(Target::Station {
            position_ned_m,
            yaw_rad,
        });
        if self.mode != Mode::Guided {
            self.enter(Mode::Guided, None);
        }
    }

    /// Changes mode. `Auto` resumes the mission at its current item.
    pub fn set_mode(&mut self, mode: Mode, pose: &PoseEstimate) -> Result<(), Refusal> {
        match mode {
            Mode::Auto if self.mission.is_empty() => return Err(Refusal::NoMission),
            Mode::Guided if self.guided.is_none() => return Err(Refusal::NoSetpoint),
            _ => {}
        }
        if mode == Mode::Auto && self.navigator.is_complete() {
            self.rebuild_navigator();
        }
        self.enter(mode, Some(pose));
        Ok(())
    }

    fn enter(&mut self, mode: Mode, pose: Option<&PoseEstimate>) {
        if let Some(p) = pose {
            self.capture_station(p);
        }
        if mode == Mode::Land || mode == Mode::Return {
            self.land_height_sp_m = None;
            self.descend_since = None;
        }
        if mode == Mode::Return {
            let from = pose.map_or(self.home_ned_m, |p| p.position_ned_m);
            let steps = vec![Step::ReturnToLaunch { seq: 0 }];
            self.return_nav = Some(Navigator::new(
                steps,
                self.return_target(from),
                nav_settings(&self.config),
            ));
        }
        if mode != self.mode {
            self.reset_loops();
        }
        self.mode = mode;
    }

    fn capture_station(&mut self, pose: &PoseEstimate) {
        self.station = Some(Target::Station {
            position_ned_m: pose.position_ned_m,
            yaw_rad: Some(pose.yaw_rad),
        });
    }

    fn rebuild_navigator(&mut self) {
        self.navigator = Navigator::new(
            self.mission.clone(),
            self.home_ned_m,
            nav_settings(&self.config),
        );
    }

    fn reset_loops(&mut self) {
        self.distance.reset();
        self.height.reset();
        self.heading.reset();
        self.last_mix = MixerOutput::default();
        self.governor_limited = false;
        self.keeper = None;
        self.corner = Corner::default();
        self.drift_velocity_ned_mps = None;
    }

    /// One control step at time `now` with the current pose estimate.
    pub fn update(&mut self, now: Duration, pose: &PoseEstimate) -> ControlOutput {
        let dt_s = self
            .last_now
            .map_or(0.0, |t| now.saturating_sub(t).as_secs_f64());
        self.last_now = Some(now);
        let mut out = ControlOutput::default();
        if !self.armed {
            return out;
        }
        let v = [pose.velocity_ned_mps[0], pose.velocity_ned_mps[1]];
        let tau_s = self.config.guidance.drift_filter_s;
        self.drift_velocity_ned_mps = Some(match self.drift_velocity_ned_mps {
            Some(lp) if tau_s > 0.0 => {
                let a = dt_s / (tau_s + dt_s);
                [lp[0] + a * (v[0] - lp[0]), lp[1] + a * (v[1] - lp[1])]
            }
            _ => v,
        });
        let target = self.target(now, pose, dt_s, &mut out.events);
        out.target = Some(target);
        let demand = self.control(now, target, pose, dt_s, &mut out);
        let mixed = mix(&self.config.mixer, demand);
        self.last_mix = mixed;
        out.controls = mixed.controls;
        out.demand = demand;
        out.achieved = mixed.achieved;
        out
    }

    fn target(
        &mut self,
        now: Duration,
        pose: &PoseEstimate,
        dt_s: f64,
        events: &mut Vec<Event>,
    ) -> Target {
        let station = self.station.unwrap_or(Target::Station {
            position_ned_m: pose.position_ned_m,
            yaw_rad: Some(pose.yaw_rad),
        });
        match self.mode {
            Mode::Hold => station,
            Mode::Guided => self.guided.unwrap_or(station),
            Mode::Auto if self.paused => station,
            Mode::Auto => {
                let mut nav_events = Vec::new();
                let t = self.navigator.update(now, pose.nav(), &mut nav_events);
                let mut complete = false;
                for e in nav_events {
                    events.push(match e {
                        NavEvent::Current(s) => Event::CurrentItem(s),
                        NavEvent::Reached(s) => Event::ItemReached(s),
                        NavEvent::Complete => {
                            complete = true;
                            Event::MissionComplete
                        }
                    });
                }
                if complete {
                    if let Target::Descend { .. } = t {
                        self.finish_landing(events);
                    } else {
                        self.station = Some(t);
                        self.enter(Mode::Hold, None);
                        events.push(Event::ModeChanged(Mode::Hold));
                    }
                }
                self.descend_profile(now, t, pose, dt_s)
            }
            Mode::Return => {
                let mut nav_events = Vec::new();
                let nav = self.return_nav.get_or_insert_with(|| {
                    Navigator::new(
                        vec![Step::ReturnToLaunch { seq: 0 }],
                        self.home_ned_m,
                        nav_settings(&self.config),
                    )
                });
                let t = nav.update(now, pose.nav(), &mut nav_events);
                if nav_events.contains(&NavEvent::Complete) {
                    self.finish_landing(events);
                }
                self.descend_profile(now, t, pose, dt_s)
            }
            Mode::Land => {
                let xy = match station {
                    Target::Station { position_ned_m, .. } => {
                        [position_ned_m[0], position_ned_m[1]]
                    }
                    _ => [pose.position_ned_m[0], pose.position_ned_m[1]],
                };
                if pose.height_m() <= self.config.guidance.landed_height_m
                    && self.land_height_sp_m.is_some_and(|h| h <= 0.0)
                {
                    self.finish_landing(events);
                }
                self.descend_profile(now, Target::Descend { xy_ned_m: xy }, pose, dt_s)
            }
        }
    }

    fn finish_landing(&mut self, events: &mut Vec<Event>) {
        self.disarm();
        self.mode = Mode::Hold;
        self.station = None;
        self.descend_since = None;
        self.descending = false;
        events.push(Event::Landed);
    }

    /// Turns a descend target into a station target with a height setpoint that ramps down
    /// once the blimp holds the point (so it lands on the spot), at once while horizontal
    /// thrust is inhibited (no position to hold), and at the latest [`DESCEND_WAIT_S`] after
    /// the descent was asked for.
    fn descend_profile(
        &mut self,
        now: Duration,
        target: Target,
        pose: &PoseEstimate,
        dt_s: f64,
    ) -> Target {
        match target {
            Target::Descend { xy_ned_m } => {
                let rate = self.config.guidance.descent_rate_mps;
                let since = *self.descend_since.get_or_insert(now);
                let holding = self.keeper.is_some_and(|k| {
                    matches!(k.phase, Phase::Hold { .. })
                        && (k.xy_ned_m[0] - xy_ned_m[0]).hypot(k.xy_ned_m[1] - xy_ned_m[1])
                            < SAME_POINT_M
                });
                let go = holding
                    || self.horizontal_inhibit
                    || now.saturating_sub(since).as_secs_f64() >= DESCEND_WAIT_S;
                self.descending = go;
                let h = self.land_height_sp_m.unwrap_or(pose.height_m());
                let h = if go { (h - rate * dt_s).max(-0.2) } else { h };
                self.land_height_sp_m = Some(h);
                Target::Station {
                    position_ned_m: [xy_ned_m[0], xy_ned_m[1], -h],
                    yaw_rad: None,
                }
            }
            t => {
                self.land_height_sp_m = None;
                self.descend_since = None;
                self.descending = false;
                t
            }
        }
    }

    fn control(
        &mut self,
        now: Duration,
        target: Target,
        pose: &PoseEstimate,
        dt_s: f64,
        out: &mut ControlOutput,
    ) -> Wrench {
        let (position, cmd) = match target {
            Target::Travel {
                position_ned_m,
                from_ned_m,
                before_ned_m,
            } => {
                self.keeper = None;
                (
                    position_ned_m,
                    self.travel(position_ned_m, from_ned_m, before_ned_m, pose, dt_s),
                )
            }
            Target::Station {
                position_ned_m,
                yaw_rad,
            } => (
                position_ned_m,
                self.keep_station(now, position_ned_m, yaw_rad, pose),
            ),
            Target::Descend { xy_ned_m } => {
                let p = [xy_ned_m[0], xy_ned_m[1], pose.position_ned_m[2]];
                (p, self.keep_station(now, p, None, pose))
            }
        };
        let g = self.config.guidance;
        let heading_error = wrap_pi(cmd.yaw_sp - pose.yaw_rad);

        let sat = self.last_mix;
        let mut fwd_sat = sat.forward;
        if self.governor_limited {
            fwd_sat.upper = true;
        }
        // Forward speed: the rate of -along (the blimp closes on a point ahead of it).
        let v_fwd = pose.velocity_ned_mps[0] * pose.yaw_rad.cos()
            + pose.velocity_ned_mps[1] * pose.yaw_rad.sin();
        let d = self
            .distance
            .update_with_rate(0.0, -cmd.along_m, v_fwd, dt_s, fwd_sat);
        let mut forward = if cmd.fade {
            d.output * fade(heading_error.abs(), g.fade_start_rad, g.fade_end_rad)
        } else {
            d.output
        };
        // Speed governor: the forward force keeps the speed along the axis within the band the
        // guidance allows (braking with reverse thrust above it, pushing below it).
        let (lo_mps, hi_mps) = cmd.speed_band_mps;
        let cap = g.speed_gain_n_per_mps * (hi_mps - v_fwd);
        self.governor_limited = forward > cap;
        if forward > cap {
            forward = cap;
        }
        forward = forward.max(g.speed_gain_n_per_mps * (lo_mps - v_fwd));
        // The last part of a landing comes straight down (see `final_descent_height_m`).
        let no_horizontal = self.horizontal_inhibit
            || (self.descending && pose.height_m() < g.final_descent_height_m);
        if no_horizontal {
            forward = 0.0;
        }

        let h = self
            .height
            .update(-position[2], pose.height_m(), dt_s, sat.up);
        let yaw_sp = if no_horizontal {
            self.inhibit_yaw(target, pose)
        } else {
            cmd.yaw_sp
        };
        let yaw =
            self.heading
                .update_with_rate(yaw_sp, pose.yaw_rad, pose.yaw_rate_radps, dt_s, sat.yaw);
        out.distance_terms = d;
        out.height_terms = h;
        out.heading_terms = yaw;
        Wrench {
            forward_n: forward,
            up_n: h.output,
            yaw_nm: yaw.output,
        }
    }

    /// The heading held while horizontal thrust is inhibited: the station's, else the current
    /// one.
    fn inhibit_yaw(&self, target: Target, pose: &PoseEstimate) -> f64 {
        match (target, self.keeper) {
            (
                Target::Station {
                    yaw_rad: Some(y), ..
                },
                _,
            ) => y,
            (
                _,
                Some(Keeper {
                    phase: Phase::Hold { yaw_rad, .. },
                    ..
                }),
            ) => yaw_rad,
            _ => pose.yaw_rad,
        }
    }

    /// Flying a mission leg to `position_ned_m`: along the leg from `from_ned_m` (line
    /// following), or pointing at the waypoint (the paper's steering, and where there is no
    /// leg). With line following, a leg that starts where the leg from `before_ned_m` ended
    /// is a corner: the blimp keeps to the leg it came on, slowing down, until it is
    /// [`GuidanceConfig::corner_turn_m`](crate::GuidanceConfig) short of the corner, then turns
    /// onto the new leg and accelerates along it.
    fn travel(
        &mut self,
        position_ned_m: [f64; 3],
        from_ned_m: Option<[f64; 3]>,
        before_ned_m: Option<[f64; 3]>,
        pose: &PoseEstimate,
        dt_s: f64,
    ) -> Horizontal {
        let g = self.config.guidance;
        let p = pose.position_ned_m;
        let distance_m = horizontal_distance_m(p, position_ned_m);
        let bearing = bearing_rad(p, position_ned_m);
        let cruise = self.cruise_speed_mps();
        if g.steering != Steering::LineFollowing {
            self.corner = Corner::default();
            let yaw_sp = if distance_m < 1e-3 {
                pose.yaw_rad
            } else {
                let v = self.drift_velocity_ned_mps.unwrap_or(v_ne(pose));
                let v_aim = cruise.min(g.approach_gain_per_s * distance_m);
                wrap_pi(bearing + self.drift_correction_with(bearing, v_aim, v, pose))
            };
            return Horizontal {
                yaw_sp,
                along_m: along_axis_m(pose, position_ned_m),
                speed_band_mps: course_band(
                    bearing,
                    cruise.min(g.approach_gain_per_s * distance_m),
                    pose,
                ),
                fade: true,
            };
        }
        let leg = from_ned_m.map(|from| Leg::new(from, position_ned_m));
        if self.corner.leg != leg {
            self.corner = Corner {
                leg,
                turned: false,
                integral_m_s: 0.0,
            };
        }
        // Short of the corner on the leg the blimp came on: stay on that leg.
        let previous = before_ned_m
            .zip(from_ned_m)
            .map(|(b, a)| Leg::new(b, a))
            .filter(|prev| {
                !self.corner.turned
                    && prev.to_go_m(p) > g.corner_turn_m
                    && horizontal_distance_m(p, prev.to_ned_m) <= CORNER_REACH_M
            });
        if previous.is_none() {
            self.corner.turned = true;
        }
        // Past the end of the leg without having reached the waypoint, the blimp turns
        // straight for it (as PX4 does) rather than follow the line away.
        let (flown, end_m) = match previous {
            Some(prev) => (Some(prev), prev.to_go_m(p)),
            None => (leg.filter(|l| l.to_go_m(p) > 0.0), distance_m),
        };
        let course = match flown {
            Some(l) => {
                let xt = l.cross_track_m(p);
                let course_now = l.bearing_rad().unwrap_or(bearing);
                // The integral of the cross-track error (against a steady drift) runs while
                // the blimp is on the leg's course, not while it turns onto it.
                if previous.is_none()
                    && wrap_pi(course_now - pose.yaw_rad).abs() <= g.fade_start_rad
                {
                    let limit = XT_INTEGRAL_MAX_M / g.xt_integral_per_s.max(1e-9);
                    self.corner.integral_m_s =
                        (self.corner.integral_m_s + xt * dt_s).clamp(-limit, limit);
                }
                let offset_m = xt
                    + if previous.is_none() {
                        g.xt_integral_per_s * self.corner.integral_m_s
                    } else {
                        0.0
                    };
                wrap_pi(course_now + (-offset_m).atan2(g.lookahead_m))
            }
            None => bearing,
        };
        // Slow down for the end of the leg: at the corner's turn, the corner speed.
        let speed_mps = cruise
            .min(g.corner_speed_mps + g.approach_gain_per_s * (end_m - g.corner_turn_m).max(0.0));
        let yaw_sp = if distance_m < 1e-3 {
            pose.yaw_rad
        } else {
            let v = self.drift_velocity_ned_mps.unwrap_or(v_ne(pose));
            wrap_pi(course + self.drift_correction_with(course, speed_mps, v, pose))
        };
        Horizontal {
            yaw_sp,
            along_m: along_axis_m(pose, position_ned_m),
            speed_band_mps: course_band(course, speed_mps, pose),
            fade: true,
        }
    }

    /// Steer the velocity, not just the nose: the thrust direction turns against the velocity
    /// across `course` (a blimp keeps sliding after a turn), bounded so the blimp never turns
    /// away from where it is going, rad. None while the nose is more than the fade end off
    /// the course (a corner): the blimp first turns onto it, braking along its axis, rather
    /// than swing round the far side.
    fn drift_correction(&self, course_rad: f64, distance_m: f64, pose: &PoseEstimate) -> f64 {
        let g = self.config.guidance;
        let v_aim = self
            .cruise_speed_mps()
            .min(g.approach_gain_per_s * distance_m);
        self.drift_correction_with(course_rad, v_aim, v_ne(pose), pose)
    }

    /// [`Self::drift_correction`] for a speed `v_aim_mps` along the course and a horizontal
    /// velocity `velocity_ne_mps` (north, east), rad.
    fn drift_correction_with(
        &self,
        course_rad: f64,
        v_aim_mps: f64,
        velocity_ne_mps: [f64; 2],
        pose: &PoseEstimate,
    ) -> f64 {
        let g = self.config.guidance;
        if wrap_pi(course_rad - pose.yaw_rad).abs() > g.fade_end_rad {
            return 0.0;
        }
        let v = velocity_ne_mps;
        let cross_mps = -v[0] * course_rad.sin() + v[1] * course_rad.cos();
        (-g.drift_gain * cross_mps)
            .atan2(v_aim_mps.max(0.02))
            .clamp(-g.max_drift_correction_rad, g.max_drift_correction_rad)
    }

    /// Keeping station at `position_ned_m` (its z is the height setpoint, handled apart): an
    /// approach along the line from where the blimp was, then, within the capture radius, a
    /// fixed heading (`yaw_rad`, else the heading on capture) with forward and reverse thrust
    /// along the axis only. Beyond the station radius it approaches afresh.
    fn keep_station(
        &mut self,
        now: Duration,
        position_ned_m: [f64; 3],
        yaw_rad: Option<f64>,
        pose: &PoseEstimate,
    ) -> Horizontal {
        let g = self.config.guidance;
        let p = pose.position_ned_m;
        let xy = [position_ned_m[0], position_ned_m[1]];
        let point = [xy[0], xy[1], p[2]];
        let distance_m = horizontal_distance_m(p, point);
        let slow = pose.velocity_ned_mps[0].hypot(pose.velocity_ned_mps[1]) <= SETTLED_MPS;
        let hold = || Phase::Hold {
            yaw_rad: pose.yaw_rad,
            since: now,
            settled: false,
        };
        // A new approach starts from here; a blimp already heading for the point (within the
        // fade start) goes on without stopping to turn.
        let approach = || {
            let bearing = bearing_rad(p, point);
            let behind = wrap_pi(bearing - pose.yaw_rad).abs() > FRAC_PI_2;
            let reverse = behind && distance_m <= REVERSE_RADII * g.station_radius_m;
            let want = if reverse {
                wrap_pi(bearing + PI)
            } else {
                bearing
            };
            Phase::Approach {
                leg: Leg::new(p, point),
                reverse,
                aligned: wrap_pi(want - pose.yaw_rad).abs() <= g.fade_start_rad,
            }
        };
        let previous = self.keeper.filter(|k| {
            let moved_m = (k.xy_ned_m[0] - xy[0]).hypot(k.xy_ned_m[1] - xy[1]);
            moved_m < SAME_POINT_M
                || (matches!(k.phase, Phase::Hold { .. }) && distance_m <= g.station_capture_m)
        });
        let phase = match previous.map(|k| k.phase) {
            None if distance_m <= g.station_capture_m => hold(),
            None => approach(),
            Some(Phase::Approach { .. }) if distance_m <= g.station_capture_m => hold(),
            Some(Phase::Approach { leg, .. })
                if leg.to_go_m(p) < g.station_capture_m
                    || distance_m > leg.length_m() + g.station_radius_m =>
            {
                // Beside the point, past it or pushed away: a new approach from here.
                approach()
            }
            // Coming down, the blimp does not turn away to chase the point (the camera sees
            // less and less of the room: a bad fix near the floor must not fly it off).
            Some(Phase::Hold { .. }) if distance_m > g.station_radius_m && !self.descending => {
                approach()
            }
            // Once it has stopped, it turns to the heading asked for (turning while it still
            // moves would leave it sliding sideways, which it cannot brake).
            Some(Phase::Hold {
                yaw_rad: held,
                since,
                settled: was,
            }) => {
                let settled = was || (slow && now.saturating_sub(since).as_secs_f64() >= SETTLE_S);
                Phase::Hold {
                    yaw_rad: if settled {
                        yaw_rad.unwrap_or(held)
                    } else {
                        held
                    },
                    since,
                    settled,
                }
            }
            Some(Phase::Approach {
                reverse,
                aligned: false,
                ..
            }) => {
                // Turn first, then go: thrust while turning would curve the path, and the
                // blimp cannot brake the sideways drift that leaves. The leg starts where the
                // blimp is once it has turned.
                let bearing = bearing_rad(p, point);
                let want = if reverse {
                    wrap_pi(bearing + PI)
                } else {
                    bearing
                };
                Phase::Approach {
                    leg: Leg::new(p, point),
                    reverse,
                    aligned: wrap_pi(want - pose.yaw_rad).abs() <= ALIGNED_RAD
                        && pose.yaw_rate_radps.abs() <= ALIGNED_RATE_RADPS,
                }
            }
            Some(phase) => phase,
        };
        self.keeper = Some(Keeper {
            xy_ned_m: xy,
            phase,
        });
        let cruise = self.cruise_speed_mps();
        let speed_mps = cruise.min(g.approach_gain_per_s * distance_m);
        match phase {
            Phase::Hold { yaw_rad, .. } => Horizontal {
                yaw_sp: yaw_rad,
                along_m: along_axis_m(pose, point),
                // Turning on the spot: brake along the axis, no push (a push while the nose
                // swings would leave the blimp sliding sideways).
                speed_band_mps: if wrap_pi(yaw_rad - pose.yaw_rad).abs() > HOLD_TURNING_RAD {
                    (0.0, 0.0)
                } else {
                    (-cruise, cruise)
                },
                fade: false,
            },
            Phase::Approach {
                leg,
                reverse,
                aligned,
            } => {
                // Within a look-ahead of the point the heading stops chasing: straight on
                // along the leg (corrections there would swing the nose on every bit of
                // position noise and make the blimp miss the point sideways).
                let near = distance_m <= g.station_radius_m.max(g.lookahead_m);
                let course = match (near, leg.bearing_rad()) {
                    (true, Some(b)) => b,
                    _ => leg
                        .pursuit_course_rad(p, g.lookahead_m)
                        .unwrap_or_else(|| bearing_rad(p, point)),
                };
                let thrust = if aligned && !near {
                    wrap_pi(course + self.drift_correction(course, distance_m, pose))
                } else {
                    course
                };
                Horizontal {
                    yaw_sp: if reverse {
                        wrap_pi(thrust + PI)
                    } else {
                        thrust
                    },
                    along_m: along_axis_m(pose, point),
                    speed_band_mps: if aligned {
                        course_band(course, speed_mps, pose)
                    } else {
                        (0.0, 0.0)
                    },
                    fade: true,
                }
            }
        }
    }
}

/// A corner is flown as one only this close to it (farther, the blimp was elsewhere: it flies
/// the new leg), m.
const CORNER_REACH_M: f64 = 1.0;

/// The cross-track integral shifts the line by at most this much, m.
const XT_INTEGRAL_MAX_M: f64 = 0.2;

/// Line following state: the leg flown, whether its corner is turned, the cross-track
/// integral.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Corner {
    /// The leg this state is for.
    leg: Option<Leg>,
    /// The turn onto this leg has begun (the blimp does not go back to the previous leg).
    turned: bool,
    /// Integral of the cross-track error along this leg, m*s.
    integral_m_s: f64,
}

/// A descent waits at most this long for the blimp to hold its point, s.
const DESCEND_WAIT_S: f64 = 20.0;

/// A station point that moved less than this is the same point (a setpoint stream), m.
const SAME_POINT_M: f64 = 1e-3;

/// A station point behind the blimp within this many station radii is approached tail first
/// (reverse thrust) rather than turning round.
const REVERSE_RADII: f64 = 2.0;

/// Slower than this, and at least [`SETTLE_S`] after capture, the blimp counts as stopped on
/// its point, m/s.
const SETTLED_MPS: f64 = 0.03;

/// See [`SETTLED_MPS`], s.
const SETTLE_S: f64 = 3.0;

/// An approach starts moving once the nose is this close to the leg's bearing, rad.
const ALIGNED_RAD: f64 = 0.05;

/// ... and turning slower than this, rad/s.
const ALIGNED_RATE_RADPS: f64 = 0.05;

/// Holding a point, the blimp is turning on the spot while its heading is this far off, rad.
const HOLD_TURNING_RAD: f64 = 0.1;

/// What the horizontal guidance asks of the distance and heading loops.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Horizontal {
    /// Heading setpoint, rad.
    yaw_sp: f64,
    /// Distance to the point along the body axis, positive ahead, m.
    along_m: f64,
    /// Speeds along the body axis the forward force keeps to, `(lowest, highest)`, m/s
    /// (negative: backing up).
    speed_band_mps: (f64, f64),
    /// Fade the forward force out with the heading error (travelling, not holding).
    fade: bool,
}

/// Station keeping state.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Keeper {
    /// The point kept, local NED north and east, m.
    xy_ned_m: [f64; 2],
    /// What the blimp is doing about it.
    phase: Phase,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    /// Flying to the point along the leg from where the approach began; `reverse`: tail first;
    /// `aligned`: the turn onto the leg is done (until then, no thrust but braking).
    Approach {
        leg: Leg,
        reverse: bool,
        aligned: bool,
    },
    /// On the point since `since`: this heading held, thrust along the axis only;
    /// `settled`: it has stopped (and may turn to the heading asked for).
    Hold {
        yaw_rad: f64,
        since: Duration,
        settled: bool,
    },
}

/// The band of speeds along the body axis for flying `course_rad` at `speed_mps`: between zero
/// and the desired velocity's component along the axis, so the blimp brakes (reverse thrust)
/// when it moves along its axis faster than the course asks, and does not back away from a
/// course ahead of it, m/s.
fn course_band(course_rad: f64, speed_mps: f64, pose: &PoseEstimate) -> (f64, f64) {
    let v = speed_mps * wrap_pi(course_rad - pose.yaw_rad).cos();
    (v.min(0.0), v.max(0.0))
}

/// The horizontal velocity of `pose`, `[north, east]`, m/s.
fn v_ne(pose: &PoseEstimate) -> [f64; 2] {
    [pose.velocity_ned_mps[0], pose.velocity_ned_mps[1]]
}

/// Distance from the blimp to `point` along its body axis, positive ahead, m.
fn along_axis_m(pose: &PoseEstimate, point: [f64; 3]) -> f64 {
    let (dn, de) = (
        point[0] - pose.position_ned_m[0],
        point[1] - pose.position_ned_m[1],
    );
    dn * pose.yaw_rad.cos() + de * pose.yaw_rad.sin()
}

/// 1 below `start`, 0 at and beyond `end`, linear between.
fn fade(error_rad: f64, start_rad: f64, end_rad: f64) -> f64 {
    if error_rad <= start_rad {
        1.0
    } else if error_rad >= end_rad || end_rad <= start_rad {
        0.0
    } else {
        1.0 - (error_rad - start_rad) / (end_rad - start_rad)
    }
}

fn nav_settings(c: &AutopilotConfig) -> NavSettings {
    NavSettings {
        acceptance_radius_m: c.guidance.acceptance_radius_m,
        height_tolerance_m: c.guidance.height_tolerance_m,
        yaw_tolerance_rad: c.guidance.yaw_tolerance_rad,
        landed_height_m: c.guidance.landed_height_m,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: Duration = Duration::from_millis(33);

    fn pose(x: f64, y: f64, h: f64, yaw: f64) -> PoseEstimate {
        PoseEstimate {
            position_ned_m: [x, y, -h],
            yaw_rad: yaw,
            ..PoseEstimate::default()
        }
    }

    /// The heading setpoint of an update, rad.
    fn yaw_sp(ap: &Autopilot, out: &ControlOutput, p: &PoseEstimate) -> f64 {
        wrap_pi(p.yaw_rad + out.heading_terms.p / ap.config().heading.kp)
    }

    fn on_leg(steering: Steering) -> f64 {
        let mut cfg = AutopilotConfig::default();
        cfg.guidance.steering = steering;
        let mut ap = Autopilot::new(cfg);
        let wp = |seq, x| Step::Waypoint {
            seq,
            target_ned_m: [x, 0.0, -1.5],
            acceptance_radius_m: None,
            hold_s: 0.0,
            yaw_rad: None,
        };
        ap.set_mission(vec![wp(0, 0.0), wp(1, 3.0)]);
        let start = pose(0.0, 0.0, 1.5, 0.0);
        ap.arm(&start);
        ap.start_mission(None).expect("mission");
        ap.update(DT, &start);
        // Pushed 0.4 m east of the leg from (0, 0) to (3, 0), facing along it.
        let off = pose(1.0, 0.4, 1.5, 0.0);
        let out = ap.update(DT * 2, &off);
        yaw_sp(&ap, &out, &off)
    }

    #[test]
    fn line_following_turns_back_to_the_leg_the_paper_points_at_the_waypoint() {
        let line = on_leg(Steering::LineFollowing);
        let paper = on_leg(Steering::PointAtWaypoint);
        let at_waypoint = (-0.4f64).atan2(2.0);
        assert!(
            (paper - at_waypoint).abs() < 1e-6,
            "{paper} vs {at_waypoint}"
        );
        // Back towards the line by atan(0.4 / look-ahead), more than the waypoint's bearing.
        let back = (-0.4f64).atan2(AutopilotConfig::default().guidance.lookahead_m);
        assert!((line - back).abs() < 1e-6, "{line} vs {back}");
        assert!(line < paper - 0.1, "{line} {paper}");
    }

    #[test]
    fn a_corner_is_turned_short_of_it_on_the_leg_flown_in() {
        // GIVEN legs (0, 0) -> (2, 0) -> (2, 2) and a turn 0.1 m short of the corner,
        let mut cfg = AutopilotConfig::default();
        cfg.guidance.corner_turn_m = 0.1;
        let lookahead = cfg.guidance.lookahead_m;
        let mut ap = Autopilot::new(cfg);
        let wp = |seq, x, y| Step::Waypoint {
            seq,
            target_ned_m: [x, y, -1.5],
            acceptance_radius_m: None,
            hold_s: 0.0,
            yaw_rad: None,
        };
        ap.set_mission(vec![wp(0, 0.0, 0.0), wp(1, 2.0, 0.0), wp(2, 2.0, 2.0)]);
        let start = pose(0.0, 0.0, 1.5, 0.0);
        ap.arm(&start);
        ap.start_mission(None).expect("mission");
        ap.update(DT, &start);
        // WHEN the corner (2, 0) is reached 0.2 m short of it, THEN the blimp keeps to the
        // first leg, north,
        let short = pose(1.8, 0.02, 1.5, 0.0);
        let out = ap.update(DT * 2, &short);
        assert_eq!(ap.current_item(), Some(2));
        let along_first = (-0.02f64).atan2(lookahead);
        assert!(
            (yaw_sp(&ap, &out, &short) - along_first).abs() < 1e-6,
            "{out:?}"
        );
        // and 0.05 m short of it turns onto the second leg, east (0.05 m right of it),
        let turn = pose(1.95, 0.0, 1.5, 0.0);
        let out = ap.update(DT * 3, &turn);
        let onto_second = FRAC_PI_2 - 0.05f64.atan2(lookahead);
        assert!(
            (yaw_sp(&ap, &out, &turn) - onto_second).abs() < 1e-6,
            "{out:?}"
        );
        // and does not turn back to the first leg once it has begun the turn.
        let out = ap.update(DT * 4, &short);
        let second = FRAC_PI_2 - 0.2f64.atan2(lookahead);
        assert!((yaw_sp(&ap, &out, &short) - second).abs() < 1e-6, "{out:?}");
    }

    #[test]
    fn on_the_point_the_heading_is_held_and_the_blimp_backs_up() {
        let mut ap = Autopilot::new(AutopilotConfig::default());
        let p = pose(0.0, 0.0, 1.5, 0.3);
        ap.arm(&p);
        // 5 cm behind the blimp: inside the capture radius.
        ap.set_guided_target([-0.05 * 0.3f64.cos(), -0.05 * 0.3f64.sin(), -1.5], None);
        ap.update(DT, &p);
        let out = ap.update(DT * 2, &p);
        assert!(
            (yaw_sp(&ap, &out, &p) - 0.3).abs() < 1e-9,
            "heading chases: {out:?}"
        );
        assert!(out.demand.forward_n < 0.0, "no reverse thrust: {out:?}");
        // 5 cm to the side: nothing to do along the axis, and still no turn.
        ap.set_guided_target([-0.05 * 0.3f64.sin(), 0.05 * 0.3f64.cos(), -1.5], None);
        let out = ap.update(DT * 3, &p);
        assert!((yaw_sp(&ap, &out, &p) - 0.3).abs() < 1e-9, "{out:?}");
        assert!(out.demand.forward_n.abs() < 1e-3, "{out:?}");
    }

    #[test]
    fn a_far_point_is_turned_to_before_the_blimp_moves() {
        let mut ap = Autopilot::new(AutopilotConfig::default());
        let p = pose(0.0, 0.0, 1.5, 0.0);
        ap.arm(&p);
        ap.set_guided_target([0.0, 1.0, -1.5], Some(0.0));
        let out = ap.update(DT, &p);
        let out2 = ap.update(DT * 2, &p);
        for o in [&out, &out2] {
            assert!(
                (yaw_sp(&ap, o, &p) - FRAC_PI_2).abs() < 1e-6,
                "not turning to the point: {o:?}"
            );
            assert!(
                o.demand.forward_n.abs() < 1e-9,
                "moves while turning: {o:?}"
            );
        }
        // Facing it: off it goes.
        let facing = pose(0.0, 0.0, 1.5, FRAC_PI_2);
        let out = ap.update(DT * 3, &facing);
        assert!(out.demand.forward_n > 0.0, "{out:?}");
    }

    #[test]
    fn a_landing_waits_until_the_blimp_holds_its_point() {
        let mut ap = Autopilot::new(AutopilotConfig::default());
        let away = pose(0.2, 0.0, 1.5, 0.0);
        ap.arm(&away);
        ap.set_mode(Mode::Return, &away).expect("return");
        // 0.2 m from home: inside the acceptance radius, so the return descends over home,
        // but the blimp is not on it yet.
        let mut t = Duration::ZERO;
        let height_sp =
            |ap: &mut Autopilot, p: &PoseEstimate, t: Duration| match ap.update(t, p).target {
                Some(Target::Station { position_ned_m, .. }) => -position_ned_m[2],
                other => panic!("{other:?}"),
            };
        for _ in 0..30 {
            t += DT;
            assert!((height_sp(&mut ap, &away, t) - 1.5).abs() < 1e-9);
        }
        // On the point: the height setpoint ramps down.
        let home = pose(0.01, 0.0, 1.5, 0.0);
        t += DT;
        let first = height_sp(&mut ap, &home, t);
        for _ in 0..30 {
            t += DT;
        }
        let later = height_sp(&mut ap, &home, t);
        assert!(later < first - 0.15, "{first} -> {later}");
        // Held away for longer than the wait: it comes down anyway.
        let mut ap = Autopilot::new(AutopilotConfig::default());
        ap.arm(&away);
        ap.set_mode(Mode::Return, &away).expect("return");
        let mut t = Duration::ZERO;
        for _ in 0..((DESCEND_WAIT_S + 2.0) / DT.as_secs_f64()) as usize {
            t += DT;
            height_sp(&mut ap, &away, t);
        }
        assert!(height_sp(&mut ap, &away, t + DT) < 1.4);
    }
}
