//! The autopilot: modes, the paper's three PID controllers (distance -> forward force,
//! height -> vertical force, heading -> yaw torque) and the mixer, one [`Autopilot::update`]
//! per control step.

use std::time::Duration;

use crate::angle::{bearing_rad, horizontal_distance_m, wrap_pi};
use crate::config::AutopilotConfig;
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
    home_ned_m: [f64; 3],
    rally_ned_m: Vec<[f64; 3]>,
    speed_override_mps: Option<f64>,
    distance: Pid,
    height: Pid,
    heading: Pid,
    last_now: Option<Duration>,
    last_mix: MixerOutput,
    governor_limited: bool,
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
            home_ned_m: [0.0; 3],
            rally_ned_m: Vec::new(),
            speed_override_mps: None,
            last_now: None,
            last_mix: MixerOutput::default(),
            governor_limited: false,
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
        let target = self.target(now, pose, dt_s, &mut out.events);
        out.target = Some(target);
        let demand = self.control(target, pose, dt_s, &mut out);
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
                self.descend_profile(t, pose, dt_s)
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
                self.descend_profile(t, pose, dt_s)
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
                self.descend_profile(Target::Descend { xy_ned_m: xy }, pose, dt_s)
            }
        }
    }

    fn finish_landing(&mut self, events: &mut Vec<Event>) {
        self.disarm();
        self.mode = Mode::Hold;
        self.station = None;
        events.push(Event::Landed);
    }

    /// Turns a descend target into a station target with a height setpoint that ramps down.
    fn descend_profile(&mut self, target: Target, pose: &PoseEstimate, dt_s: f64) -> Target {
        match target {
            Target::Descend { xy_ned_m } => {
                let rate = self.config.guidance.descent_rate_mps;
                let h = self.land_height_sp_m.unwrap_or(pose.height_m());
                let h = (h - rate * dt_s).max(-0.2);
                self.land_height_sp_m = Some(h);
                Target::Station {
                    position_ned_m: [xy_ned_m[0], xy_ned_m[1], -h],
                    yaw_rad: Some(pose.yaw_rad),
                }
            }
            t => {
                self.land_height_sp_m = None;
                t
            }
        }
    }

    fn control(
        &mut self,
        target: Target,
        pose: &PoseEstimate,
        dt_s: f64,
        out: &mut ControlOutput,
    ) -> Wrench {
        let g = self.config.guidance;
        let (position, station_yaw, travelling) = match target {
            Target::Travel { position_ned_m } => (position_ned_m, None, true),
            Target::Station {
                position_ned_m,
                yaw_rad,
            } => (position_ned_m, yaw_rad, false),
            Target::Descend { xy_ned_m } => (
                [xy_ned_m[0], xy_ned_m[1], pose.position_ned_m[2]],
                None,
                false,
            ),
        };
        let distance_m = horizontal_distance_m(pose.position_ned_m, position);
        let bearing = bearing_rad(pose.position_ned_m, position);
        let near = !travelling && distance_m <= g.station_radius_m;
        // Steer the velocity, not just the nose: aim at the target, offset against the
        // sideways drift (a blimp keeps sliding after a turn). The offset is bounded so the
        // blimp never turns away from the target.
        let v = pose.velocity_ned_mps;
        let cross_mps = -v[0] * bearing.sin() + v[1] * bearing.cos();
        let v_aim = self
            .cruise_speed_mps()
            .min(g.approach_gain_per_s * distance_m)
            .max(0.02);
        let drift_correction = (-g.drift_gain * cross_mps)
            .atan2(v_aim)
            .clamp(-g.max_drift_correction_rad, g.max_drift_correction_rad);
        let yaw_sp = if near || distance_m < 1e-3 {
            station_yaw.unwrap_or(pose.yaw_rad)
        } else {
            wrap_pi(bearing + drift_correction)
        };
        // Signed distance along the body axis: positive ahead. While travelling this is the
        // distance itself once the blimp faces the target.
        let along_m = distance_m * wrap_pi(bearing - pose.yaw_rad).cos();
        let heading_error = wrap_pi(yaw_sp - pose.yaw_rad);

        let sat = self.last_mix;
        let mut fwd_sat = sat.forward;
        if self.governor_limited {
            fwd_sat.upper = true;
        }
        // Rate of -along: the velocity component towards the target.
        let (ub_n, ub_e) = (bearing.cos(), bearing.sin());
        let closing_mps = pose.velocity_ned_mps[0] * ub_n + pose.velocity_ned_mps[1] * ub_e;
        let d = self
            .distance
            .update_with_rate(0.0, -along_m, closing_mps, dt_s, fwd_sat);
        let fade = fade(heading_error.abs(), g.fade_start_rad, g.fade_end_rad);
        let mut forward = if near { d.output } else { d.output * fade };
        // Speed governor: cap the forward force so the blimp cruises at the cruise speed.
        let v_fwd = pose.velocity_ned_mps[0] * pose.yaw_rad.cos()
            + pose.velocity_ned_mps[1] * pose.yaw_rad.sin();
        let v_max = self
            .cruise_speed_mps()
            .min(g.approach_gain_per_s * distance_m);
        let cap = g.speed_gain_n_per_mps * (v_max - v_fwd);
        self.governor_limited = forward > cap;
        if forward > cap {
            forward = cap;
        }
        let floor_cap = -g.speed_gain_n_per_mps * (self.cruise_speed_mps() + v_fwd);
        forward = forward.max(floor_cap);
        if self.horizontal_inhibit {
            forward = 0.0;
        }

        let h = self
            .height
            .update(-position[2], pose.height_m(), dt_s, sat.up);
        let yaw_sp = if self.horizontal_inhibit {
            station_yaw.unwrap_or(pose.yaw_rad)
        } else {
            yaw_sp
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
