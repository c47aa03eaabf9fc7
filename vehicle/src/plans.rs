//! The stored plans: mission-server events to persistence and the autopilot, the decoded plan
//! to steps, fence and rally points, and the checks a target or plan must pass.

use autopilot::Mode;
use mavlink::dialects::common::*;
use missions::{DecodedPlan, MissionType};

use crate::modes::VehicleMode;
use crate::telemetry::ids;
use crate::{Vehicle, limits, steps};

impl Vehicle {
    pub(crate) fn drain_missions(&mut self) {
        let mut out: Vec<MavMessage> = Vec::new();
        while let Some(o) = self.missions.poll_transmit() {
            out.push(o.message);
        }
        // A changed plan is acknowledged only once it is on disk: its MISSION_ACK(ACCEPTED)
        // waits for the write (all three for a MISSION_CLEAR_ALL of every type).
        let mut tokens: Vec<(MissionType, u64)> = Vec::new();
        let events: Vec<missions::Event> =
            std::iter::from_fn(|| self.missions.poll_event()).collect();
        for ev in &events {
            if let missions::Event::PlanChanged { mission_type, .. } = ev {
                tokens.push((*mission_type, self.persist_plan(*mission_type)));
            }
        }
        for m in out {
            let wait: Vec<u64> = match &m {
                MavMessage::MISSION_ACK(a)
                    if a.mavtype == MavMissionResult::MAV_MISSION_ACCEPTED =>
                {
                    tokens
                        .iter()
                        .filter(|(t, _)| {
                            a.mission_type == MavMissionType::MAV_MISSION_TYPE_ALL
                                || t.to_mav() == a.mission_type
                        })
                        .map(|(_, k)| *k)
                        .collect()
                }
                _ => Vec::new(),
            };
            self.hold(wait, m);
        }
        for ev in events {
            match ev {
                missions::Event::PlanChanged { mission_type, .. } => {
                    self.apply_plan(mission_type);
                    let n = self.missions.plan(mission_type).items.len();
                    self.text(
                        MavSeverity::MAV_SEVERITY_INFO,
                        format!("{mission_type:?} plan accepted: {n} items"),
                    );
                }
                missions::Event::Infeasible {
                    mission_type,
                    reason,
                    ..
                } => {
                    self.text(
                        MavSeverity::MAV_SEVERITY_WARNING,
                        format!("{mission_type:?} refused: {reason}"),
                    );
                }
                missions::Event::TransferFailed {
                    mission_type,
                    reason,
                    ..
                } => {
                    let why = match reason {
                        missions::TransferFailure::Rejected {
                            seq: Some(seq),
                            result,
                        } => format!("refused at item {seq}: {result:?}"),
                        missions::TransferFailure::Rejected { seq: None, result } => {
                            format!("refused: {result:?}")
                        }
                        other => format!("{other:?}"),
                    };
                    self.text(
                        MavSeverity::MAV_SEVERITY_WARNING,
                        format!("{mission_type:?} transfer failed: {why}"),
                    );
                }
            }
        }
    }

    /// Hands the server's decoded plan of `mission_type` to the autopilot (mission steps,
    /// rally points) or the failsafes (fence).
    pub(crate) fn apply_plan(&mut self, mission_type: MissionType) {
        match self.missions.decoded(mission_type) {
            DecodedPlan::Mission(items) => {
                let start = self.last_input.pose.position_ned_m;
                let steps = steps::to_steps(
                    items,
                    &self.config.origin,
                    start,
                    self.settings.autopilot.guidance.takeoff_height_m,
                );
                // A mission cleared in flight: hold where the blimp is, at its height
                // (as PX4 does), not where the station was last captured.
                if steps.is_empty() && self.mode() == VehicleMode::Auto(Mode::Auto) {
                    let pose = self.last_input.pose;
                    let _ = self.autopilot.set_mode(Mode::Hold, &pose);
                    self.mode_changed();
                }
                self.autopilot.set_mission(steps);
                self.mission_current_sent = None;
                self.schedule.trigger(ids::MISSION_CURRENT, self.now);
            }
            DecodedPlan::Fence(f) => {
                self.fence = (!f.is_empty()).then(|| f.clone());
                self.fence_breached = false;
            }
            DecodedPlan::Rally(points) => {
                let home = self.autopilot.home_ned_m();
                let ned = points
                    .iter()
                    .map(|p| p.resolve(&self.config.origin, home))
                    .collect();
                self.autopilot.set_rally_points(ned);
            }
        }
    }

    /// What every target is checked against now (room, limits, geofence).
    pub fn target_check(&self) -> limits::TargetCheck {
        limits::TargetCheck {
            room: self.config.room,
            limits: self.settings.limits,
            fence: self.fence.clone(),
            origin: self.config.origin,
        }
    }

    /// The check of uploads, as of now (where relative items start, the fence, the limits).
    pub(crate) fn plan_feasibility(&self) -> limits::PlanFeasibility {
        limits::PlanFeasibility {
            check: self.target_check(),
            start_ned_m: self.last_input.pose.position_ned_m,
            takeoff_height_m: self.settings.autopilot.guidance.takeoff_height_m,
            home_ned_m: self.autopilot.home_ned_m(),
        }
    }

    /// Refuses (with a STATUSTEXT) a target the validator does not allow.
    pub(crate) fn checked_target(&mut self, what: &str, ned_m: [f64; 3]) -> bool {
        match self.target_check().position(ned_m) {
            Ok(()) => true,
            Err(e) => {
                self.text(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("{what} refused: {e}"),
                );
                false
            }
        }
    }
}
