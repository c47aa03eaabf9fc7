//! The command protocol: COMMAND_LONG and COMMAND_INT, a COMMAND_ACK for every command.
//! Unknown commands get MAV_RESULT_UNSUPPORTED at once, refused ones MAV_RESULT_DENIED with a
//! STATUSTEXT that says why, and a retry (confirmation > 0) of a command already answered gets
//! the same answer again without running it twice.

use std::time::Duration;

use autopilot::Mode;
use mavlink::dialects::common::*;
use missions::MissionType;

use super::modes::{ModeRequest, VehicleMode, from_do_set_mode};
use super::telemetry::ids;
use super::{Vehicle, VehicleEvent};

/// How long an answered command is remembered for duplicate retries.
const RETRY_MEMORY: Duration = Duration::from_secs(3);
/// MAV_CMD_COMPONENT_ARM_DISARM param2 magic that forces arming/disarming.
const FORCE_MAGIC: f32 = 21196.0;

impl Vehicle {
    /// `xy` carries COMMAND_INT's frame and integer x/y (degE7 in global frames).
    pub(super) fn handle_command(
        &mut self,
        now: Duration,
        from: (u8, u8),
        command: MavCmd,
        params: [f32; 7],
        xy: Option<(u8, i32, i32)>,
        confirmation: u8,
    ) {
        let key = (from.0, from.1, command as u16);
        self.command_cache
            .retain(|_, (_, at)| now.saturating_sub(*at) < RETRY_MEMORY);
        if confirmation > 0
            && let Some((result, _)) = self.command_cache.get(&key).copied()
        {
            self.ack(from, command, result);
            return;
        }
        let result = match self.run_command(now, command, params, xy) {
            Ok(()) => MavResult::MAV_RESULT_ACCEPTED,
            Err(Refuse::Unsupported) => MavResult::MAV_RESULT_UNSUPPORTED,
            Err(Refuse::Denied(why)) => {
                self.text(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("{command:?} denied: {why}").replace("MAV_CMD_", ""),
                );
                MavResult::MAV_RESULT_DENIED
            }
            Err(Refuse::Invalid(why)) => {
                self.text(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("{command:?}: {why}").replace("MAV_CMD_", ""),
                );
                MavResult::MAV_RESULT_DENIED
            }
        };
        self.command_cache.insert(key, (result, now));
        // The ACK comes before anything the command itself produces (REQUEST_MESSAGE answers
        // follow the ACK, as the spec asks).
        let produced: Vec<MavMessage> = self.outbox.drain(self.pending_before_command..).collect();
        self.ack(from, command, result);
        self.outbox.extend(produced);
    }

    fn ack(&mut self, to: (u8, u8), command: MavCmd, result: MavResult) {
        self.outbox
            .push_back(MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                command,
                result,
                progress: 0,
                result_param2: 0,
                target_system: to.0,
                target_component: to.1,
            }));
    }

    // Superseded commands are still answered: older ground stations send them.
    #[allow(deprecated)]
    fn run_command(
        &mut self,
        now: Duration,
        command: MavCmd,
        p: [f32; 7],
        xy: Option<(u8, i32, i32)>,
    ) -> Result<(), Refuse> {
        self.pending_before_command = self.outbox.len();
        let pose = self.last_input.pose;
        match command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                let force = (p[1] - FORCE_MAGIC).abs() < 0.5;
                if p[0] >= 0.5 {
                    if self.autopilot.armed() {
                        return Ok(());
                    }
                    if !force && let Some(why) = self.arming_refusal() {
                        return Err(Refuse::Denied(why));
                    }
                    self.autopilot.arm(&pose);
                    self.events.push_back(VehicleEvent::Armed(true));
                    self.text(MavSeverity::MAV_SEVERITY_INFO, "Armed".into());
                } else {
                    if !self.autopilot.armed() {
                        return Ok(());
                    }
                    if !force && pose.height_m() > 0.3 && !self.manual {
                        return Err(Refuse::Denied(format!(
                            "in the air ({:.2} m); land first or force",
                            pose.height_m()
                        )));
                    }
                    self.autopilot.disarm();
                    self.events.push_back(VehicleEvent::Armed(false));
                    self.text(MavSeverity::MAV_SEVERITY_INFO, "Disarmed".into());
                }
                self.mode_changed();
                Ok(())
            }
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let base = p[0] as u32;
                if base & MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits() as u32 == 0 {
                    return Err(Refuse::Unsupported);
                }
                match from_do_set_mode(p[1], p[2]) {
                    None => Err(Refuse::Unsupported),
                    Some(ModeRequest::Takeoff) => self.takeoff(None),
                    Some(ModeRequest::Mode(m)) => self.change_mode(m),
                }
            }
            MavCmd::MAV_CMD_DO_SET_STANDARD_MODE => {
                let n = p[0];
                if !(n.is_finite() && n.fract() == 0.0 && (0.0..=255.0).contains(&n)) {
                    return Err(Refuse::Invalid(format!(
                        "standard mode {n} is not a number"
                    )));
                }
                match VehicleMode::from_standard_mode(n as u8) {
                    None => Err(Refuse::Unsupported),
                    Some(ModeRequest::Takeoff) => self.takeoff(None),
                    Some(ModeRequest::Mode(m)) => self.change_mode(m),
                }
            }
            MavCmd::MAV_CMD_MISSION_START => {
                let first = (p[0] > 0.0 && p[0].is_finite()).then_some(p[0] as u16);
                // The fence or the limits may have changed since the upload.
                let plan = self.missions.decoded(MissionType::Mission);
                missions::Feasibility::check(&self.plan_feasibility(), plan)
                    .map_err(|e| Refuse::Denied(format!("mission not flyable: {}", e.reason)))?;
                self.manual = false;
                self.autopilot
                    .start_mission(first)
                    .map_err(|e| Refuse::Denied(e.to_string()))?;
                self.mode_changed();
                Ok(())
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => {
                let height = (p[6].is_finite() && p[6] > 0.0).then_some(f64::from(p[6]));
                self.takeoff(height)
            }
            MavCmd::MAV_CMD_NAV_LAND => self.change_mode(VehicleMode::Auto(Mode::Land)),
            MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH => {
                self.change_mode(VehicleMode::Auto(Mode::Return))
            }
            MavCmd::MAV_CMD_DO_REPOSITION => {
                if !self.autopilot.armed() {
                    return Err(Refuse::Denied("not armed".into()));
                }
                let target = self.command_position(p, xy)?;
                let check = self.target_check();
                check
                    .position(target)
                    .map_err(|e| Refuse::Denied(e.to_string()))?;
                // Speed: -1 (or 0, NaN) keeps the current one.
                let speed = f64::from(p[0]);
                if speed > 0.0 {
                    check
                        .speed(speed)
                        .map_err(|e| Refuse::Invalid(e.to_string()))?;
                }
                let yaw = p[3].is_finite().then(|| f64::from(p[3]).to_radians());
                if speed > 0.0 {
                    self.autopilot.set_speed(Some(speed));
                }
                self.manual = false;
                self.guided_streaming = false;
                self.autopilot.set_guided_target(target, yaw);
                self.takeoff_target_ned_m = None;
                self.mode_changed();
                Ok(())
            }
            MavCmd::MAV_CMD_DO_SET_MISSION_CURRENT => {
                let seq = p[0];
                if !(seq.is_finite() && seq >= 0.0) {
                    return Err(Refuse::Invalid("bad sequence number".into()));
                }
                self.autopilot
                    .set_current_item(seq as u16)
                    .map_err(|e| Refuse::Denied(e.to_string()))?;
                self.schedule.trigger(ids::MISSION_CURRENT, now);
                Ok(())
            }
            MavCmd::MAV_CMD_DO_CHANGE_SPEED => {
                let speed = p[1];
                if speed == -2.0 || speed == -1.0 {
                    self.autopilot.set_speed(None);
                    return Ok(());
                }
                self.target_check()
                    .speed(f64::from(speed))
                    .map_err(|e| Refuse::Invalid(e.to_string()))?;
                self.autopilot.set_speed(Some(f64::from(speed)));
                Ok(())
            }
            MavCmd::MAV_CMD_DO_PAUSE_CONTINUE => {
                if self.mode() != VehicleMode::Auto(Mode::Auto) {
                    return Err(Refuse::Denied("not flying a mission".into()));
                }
                self.autopilot.set_paused(p[0] < 0.5, &pose);
                self.schedule.trigger(ids::MISSION_CURRENT, now);
                Ok(())
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE => {
                let id = p[0];
                if !(id.is_finite() && id >= 0.0) {
                    return Err(Refuse::Invalid("bad message id".into()));
                }
                self.request_message(id as u32, p[1])
            }
            MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                let v = self.autopilot_version();
                self.outbox.push_back(v);
                Ok(())
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                let (id, us) = (p[0], p[1]);
                if !(id.is_finite() && us.is_finite()) {
                    return Err(Refuse::Invalid("bad arguments".into()));
                }
                match self.schedule.set_interval(id as u32, us as i64, now) {
                    Ok(_) => Ok(()),
                    Err(super::telemetry::IntervalError::Unknown(_)) => Err(Refuse::Unsupported),
                    Err(e) => Err(Refuse::Denied(e.to_string())),
                }
            }
            MavCmd::MAV_CMD_GET_MESSAGE_INTERVAL => {
                let id = p[0] as u32;
                let interval_us = self
                    .schedule
                    .interval(id)
                    .map_or(-1, |d| d.as_micros() as i32);
                self.outbox
                    .push_back(MavMessage::MESSAGE_INTERVAL(MESSAGE_INTERVAL_DATA {
                        interval_us,
                        message_id: id as u16,
                    }));
                Ok(())
            }
            _ => Err(Refuse::Unsupported),
        }
    }

    fn takeoff(&mut self, height_m: Option<f64>) -> Result<(), Refuse> {
        if !self.autopilot.armed() {
            return Err(Refuse::Denied("not armed".into()));
        }
        let pose = self.last_input.pose;
        let h = height_m.unwrap_or(self.settings.autopilot.guidance.takeoff_height_m);
        if h < 0.1 {
            return Err(Refuse::Invalid(format!(
                "takeoff height {h:.2} m below 0.1 m"
            )));
        }
        self.target_check()
            .position([pose.position_ned_m[0], pose.position_ned_m[1], -h])
            .map_err(|e| Refuse::Invalid(format!("takeoff: {e}")))?;
        self.manual = false;
        self.guided_streaming = false;
        let p = pose.position_ned_m;
        self.autopilot
            .set_guided_target([p[0], p[1], -h], Some(pose.yaw_rad));
        self.takeoff_target_ned_m = Some([p[0], p[1], -h]);
        self.text(
            MavSeverity::MAV_SEVERITY_INFO,
            format!("Takeoff to {h:.2} m"),
        );
        self.mode_changed();
        Ok(())
    }

    pub(super) fn change_mode(&mut self, mode: VehicleMode) -> Result<(), Refuse> {
        let pose = self.last_input.pose;
        let armed = self.autopilot.armed();
        match mode {
            VehicleMode::Takeoff => return self.takeoff(None),
            VehicleMode::Manual => {
                self.manual = true;
            }
            VehicleMode::Auto(m) => {
                if armed
                    && matches!(m, Mode::Auto | Mode::Guided | Mode::Return)
                    && !self.last_input.pose_valid
                {
                    return Err(Refuse::Denied("no valid localization".into()));
                }
                self.autopilot
                    .set_mode(m, &pose)
                    .map_err(|e| Refuse::Denied(e.to_string()))?;
                self.manual = false;
            }
        }
        self.takeoff_target_ned_m = None;
        self.text(
            MavSeverity::MAV_SEVERITY_INFO,
            format!("Mode {}", mode.name()),
        );
        self.mode_changed();
        Ok(())
    }

    /// A target position from a command's params 5-7 (COMMAND_LONG: degrees; COMMAND_INT:
    /// degE7 or local metres x1e4, by frame). NaN lat/lon keeps the current position.
    fn command_position(
        &self,
        p: [f32; 7],
        xy: Option<(u8, i32, i32)>,
    ) -> Result<[f64; 3], Refuse> {
        let pose = self.last_input.pose.position_ned_m;
        let alt = if p[6].is_finite() {
            Some(f64::from(p[6]))
        } else {
            None
        };
        let frame = xy.map_or(MavFrame::MAV_FRAME_GLOBAL_RELATIVE_ALT as u8, |(f, _, _)| f);
        let (lat_lon, local) = match xy {
            Some((1 | 4 | 7, x, y)) => (None, Some((f64::from(x) / 1e4, f64::from(y) / 1e4))),
            Some((_, x, y)) => (
                (x != i32::MAX && y != i32::MAX).then(|| (f64::from(x) / 1e7, f64::from(y) / 1e7)),
                None,
            ),
            None => (
                (p[4].is_finite() && p[5].is_finite()).then(|| (f64::from(p[4]), f64::from(p[5]))),
                None,
            ),
        };
        if let Some((n, e)) = local {
            let down = alt.map_or(pose[2], |a| if frame == 4 { -a } else { a });
            return Ok(match frame {
                4 => [e, n, down],
                7 => [pose[0] + n, pose[1] + e, pose[2] + alt.unwrap_or(0.0)],
                _ => [n, e, down],
            });
        }
        let mut target = pose;
        if let Some((lat, lon)) = lat_lon {
            let ned = self
                .config
                .origin
                .to_ned(lat, lon, self.config.origin.alt_amsl_m);
            target[0] = ned[0];
            target[1] = ned[1];
        }
        if let Some(a) = alt {
            target[2] = match frame {
                0 | 5 => self.config.origin.alt_amsl_m - a,
                _ => -a,
            };
        }
        Ok(target)
    }

    fn request_message(&mut self, id: u32, param2: f32) -> Result<(), Refuse> {
        let msg = match id {
            ids::AUTOPILOT_VERSION => self.autopilot_version(),
            ids::HEARTBEAT => self.heartbeat(),
            ids::HOME_POSITION => self.home_position(),
            ids::GPS_GLOBAL_ORIGIN => self.gps_global_origin(),
            ids::SYS_STATUS => self.sys_status(&self.last_input.clone()),
            ids::EXTENDED_SYS_STATE => self.extended_sys_state(),
            ids::MISSION_CURRENT => self.mission_current(),
            ids::CURRENT_MODE => self.current_mode(),
            ids::AVAILABLE_MODES => {
                let which = param2 as i64;
                let n = VehicleMode::ALL.len() as i64;
                if which != 0 && !(1..=n).contains(&which) {
                    return Err(Refuse::Invalid(format!(
                        "mode index {which} outside 1..={n}"
                    )));
                }
                for (i, m) in VehicleMode::ALL.iter().enumerate() {
                    if which == 0 || which == i as i64 + 1 {
                        self.outbox
                            .push_back(MavMessage::AVAILABLE_MODES(AVAILABLE_MODES_DATA {
                                custom_mode: m.custom_mode(),
                                properties: MavModeProperty::empty(),
                                number_modes: n as u8,
                                mode_index: i as u8 + 1,
                                standard_mode: crate::telemetry::standard_mode(m.standard_mode()),
                                mode_name: m.name().into(),
                            }));
                    }
                }
                return Ok(());
            }
            _ => return Err(Refuse::Unsupported),
        };
        self.outbox.push_back(msg);
        Ok(())
    }

    pub(super) fn autopilot_version(&self) -> MavMessage {
        let caps = MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED;
        let version = env!("CARGO_PKG_VERSION")
            .split('.')
            .map(|s| s.parse::<u32>().unwrap_or(0))
            .collect::<Vec<_>>();
        let (major, minor, patch) = (
            version.first().copied().unwrap_or(0),
            version.get(1).copied().unwrap_or(0),
            version.get(2).copied().unwrap_or(0),
        );
        // flight_sw_version: major << 24 | minor << 16 | patch << 8 | type (255 = release).
        let sw = (major << 24) | (minor << 16) | (patch << 8) | 255;
        let _ = MissionType::Mission;
        MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
            capabilities: caps,
            uid: 0x626c_696d_7000_0000 | u64::from(self.config.system_id),
            flight_sw_version: sw,
            middleware_sw_version: 0,
            os_sw_version: 0,
            board_version: 0,
            vendor_id: 0,
            product_id: 0,
            flight_custom_version: [0; 8],
            middleware_custom_version: [0; 8],
            os_custom_version: [0; 8],
            uid2: [0; 18],
        })
    }
}

/// Why a command was not accepted.
#[derive(Debug)]
pub(super) enum Refuse {
    Unsupported,
    Denied(String),
    Invalid(String),
}
