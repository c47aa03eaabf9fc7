//! What ground stations send: [`Vehicle::handle_message`] dispatches every message (heartbeats,
//! commands, parameters, the mission protocol, setpoints, sticks) and the timers they arm.

use std::time::Duration;

use mavlink::dialects::common::*;
use mavlink::{MavHeader, Message};

use crate::telemetry::{ids, param_value};
use crate::{
    ManualInput, OUTBOX_LIMIT, PARAM_STREAM_BURST, PARAM_STREAM_INTERVAL, ParamStream, Vehicle,
    params,
};

impl Vehicle {
    /// Takes one message from a ground station (or any MAVLink peer).
    pub fn handle_message(&mut self, now: Duration, header: &MavHeader, msg: &MavMessage) {
        self.now = self.now.max(now);
        if self.outbox.len() >= OUTBOX_LIMIT {
            // The driver is not draining: answering more would only grow memory.
            self.shed_messages += 1;
            return;
        }
        let from = (header.system_id as u8, header.component_id);
        #[allow(deprecated)] // legacy MISSION_ITEM uploads are checked the same way
        let upload_item = matches!(
            msg,
            MavMessage::MISSION_ITEM_INT(_) | MavMessage::MISSION_ITEM(_)
        );
        if upload_item {
            // The upload's last item runs the feasibility check: give it today's limits.
            let check = self.plan_feasibility();
            self.missions
                .set_feasibility(Some(std::sync::Arc::new(check)));
        }
        if self.missions.handle_message(now, header, msg) {
            self.drain_missions();
            return;
        }
        if let Some(t) = msg.target_system_id()
            && t != 0
            && t != self.config.system_id
        {
            return;
        }
        match msg {
            MavMessage::HEARTBEAT(hb) if hb.mavtype == MavType::MAV_TYPE_GCS => {
                // The latest from any GCS: one still talking keeps the link alive.
                self.last_gcs_heartbeat = Some(self.last_gcs_heartbeat.map_or(now, |t| t.max(now)));
                if self.gcs_failsafe_active {
                    self.gcs_failsafe_active = false;
                    self.text(MavSeverity::MAV_SEVERITY_INFO, "GCS link regained".into());
                }
            }
            MavMessage::COMMAND_LONG(c)
                if (c.target_component == 0 || c.target_component == self.config.component_id) =>
            {
                let params = [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ];
                self.handle_command(now, from, c.command, params, None, c.confirmation);
            }
            MavMessage::COMMAND_INT(c)
                if (c.target_component == 0 || c.target_component == self.config.component_id) =>
            {
                let params = [
                    c.param1, c.param2, c.param3, c.param4, c.x as f32, c.y as f32, c.z,
                ];
                let xy = Some((c.frame as u8, c.x, c.y));
                self.handle_command(now, from, c.command, params, xy, 0);
            }
            // The legacy message (pymavlink's SET_MODE, MAVProxy on some links): answered as
            // PX4 and ArduPilot do, with the COMMAND_ACK of MAV_CMD_DO_SET_MODE. The custom
            // mode word goes whole into param2 (exact in an f32: a PX4 word has 16
            // significant bits, a Blimp mode number fewer).
            #[allow(deprecated)] // superseded, still sent: pymavlink's set_mode on some paths
            MavMessage::SET_MODE(m) => {
                let params = [
                    f32::from(m.base_mode.bits()),
                    m.custom_mode as f32,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                ];
                self.handle_command(now, from, MavCmd::MAV_CMD_DO_SET_MODE, params, None, 0);
            }
            // Streamed at a paced rate from handle_timeout, as PX4 does; a repeated request
            // restarts the stream instead of adding another.
            MavMessage::PARAM_REQUEST_LIST(_) => {
                self.param_stream = Some(ParamStream {
                    next_index: 0,
                    next_at: now,
                });
            }
            MavMessage::PARAM_REQUEST_READ(r) => {
                let name = r
                    .param_id
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string();
                let p = if r.param_index >= 0 {
                    params::by_index(&self.settings, r.param_index as u16)
                } else {
                    params::by_name(&self.settings, &name)
                };
                match p {
                    Some(p) => self.send_param(&p),
                    None => self.text(
                        MavSeverity::MAV_SEVERITY_WARNING,
                        format!("no parameter {name:?} / index {}", r.param_index),
                    ),
                }
            }
            MavMessage::PARAM_SET(s) => {
                let name = s
                    .param_id
                    .to_str()
                    .unwrap_or("")
                    .trim_end_matches('\0')
                    .to_string();
                let mut settings = self.settings.clone();
                match params::set(&mut settings, &name, s.param_value, s.param_type) {
                    Ok(p) => {
                        self.settings = settings;
                        self.autopilot.set_config(self.settings.autopilot.clone());
                        let token = self.persist_params();
                        self.hold(vec![token], param_value(&p));
                    }
                    Err(e) => {
                        // Answer with the current value so the GCS sees the set did not happen.
                        if let Some(p) = params::by_name(&self.settings, &name) {
                            self.send_param(&p);
                        }
                        self.text(
                            MavSeverity::MAV_SEVERITY_WARNING,
                            format!("PARAM_SET refused: {e}"),
                        );
                    }
                }
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => self.handle_setpoint_local(now, sp),
            MavMessage::SET_POSITION_TARGET_GLOBAL_INT(sp) => self.handle_setpoint_global(now, sp),
            // Answered as PX4 does: tc1 = our clock in ns, ts1 echoed.
            MavMessage::TIMESYNC(ts) if ts.tc1 == 0 => {
                self.outbox.push_back(MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: self.now.as_nanos().min(i64::MAX as u128) as i64,
                    ts1: ts.ts1,
                    target_system: header.system_id as u8,
                    target_component: header.component_id,
                }));
            }
            MavMessage::MANUAL_CONTROL(m) => {
                self.manual_input = Some(ManualInput {
                    x: f64::from(m.x) / 1000.0,
                    z: f64::from(m.z) / 1000.0,
                    r: f64::from(m.r) / 1000.0,
                    at: now,
                });
            }
            // Superseded by MAV_CMD_DO_SET_MISSION_CURRENT, still sent by older ground stations.
            #[allow(deprecated)]
            MavMessage::MISSION_SET_CURRENT(m) => match self.autopilot.set_current_item(m.seq) {
                Ok(()) => self.schedule.trigger(ids::MISSION_CURRENT, now),
                Err(e) => self.text(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    format!("set current refused: {e}"),
                ),
            },
            _ => {}
        }
    }

    /// Protocol timeouts (mission transfer retries). Call at least every 50 ms.
    pub fn handle_timeout(&mut self, now: Duration) {
        self.now = self.now.max(now);
        self.missions.handle_timeout(now);
        self.drain_missions();
        self.stream_params(now);
    }

    /// Sends the parameters that are due from a PARAM_REQUEST_LIST: one every
    /// [`PARAM_STREAM_INTERVAL`], at most [`PARAM_STREAM_BURST`] per call.
    pub(crate) fn stream_params(&mut self, now: Duration) {
        let Some(mut stream) = self.param_stream.take() else {
            return;
        };
        let mut sent = 0;
        while stream.next_at <= now && sent < PARAM_STREAM_BURST {
            let Some(p) = params::by_index(&self.settings, stream.next_index) else {
                return; // all sent: the stream ends
            };
            self.send_param(&p);
            sent += 1;
            stream.next_index += 1;
            stream.next_at += PARAM_STREAM_INTERVAL;
        }
        if stream.next_at + PARAM_STREAM_INTERVAL < now {
            // After a gap (a slow caller) go on from now instead of bursting.
            stream.next_at = now;
        }
        self.param_stream = Some(stream);
    }

    /// When the next message of a parameter stream is due (for a caller that sleeps).
    pub fn poll_timeout(&self) -> Option<Duration> {
        let params = self.param_stream.map(|s| s.next_at);
        match (params, self.missions.poll_timeout()) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }
}
