//! The vehicle: the autopilot plus the MAVLink services a ground station relies on, as a
//! sans-IO state machine, and the bridge's side of the gondola link ([`gondola`]). Pure logic:
//! no sockets, no clock (time is an argument), no Zenoh; `link` does the I/O around it.
//!
//! Messages from ground stations go in through [`Vehicle::handle_message`]; [`Vehicle::step`]
//! runs one control step with the current pose and sensor state and returns the motor commands;
//! everything the vehicle wants to say comes out of [`Vehicle::poll_transmit`] (to every GCS
//! endpoint) and [`Vehicle::poll_event`] (for the driver: persistence, progress printing).
#![warn(missing_docs)]

mod commands;
mod durable;
pub mod failsafe;
pub mod gondola;
pub mod limits;
pub mod modes;
pub mod params;
mod setpoints;
pub mod steps;
pub mod telemetry;

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use autopilot::{Autopilot, ControlOutput, Event as ApEvent, Mode, PoseEstimate, Wrench, mix};
use mavlink::dialects::common::*;
use mavlink::{MavHeader, Message};
use missions::{DecodedPlan, GeoOrigin, MissionServer, MissionType, TransferConfig};
use serde::{Deserialize, Serialize};

use crate::gondola::Battery;
use failsafe::FailsafeAction;
use modes::VehicleMode;
use params::Settings;
use telemetry::{Schedule, ids};

/// Identity and fixed settings of the vehicle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VehicleConfig {
    /// MAVLink system id.
    pub system_id: u8,
    /// MAVLink component id (1: autopilot, which is what QGroundControl needs).
    pub component_id: u8,
    /// Geodetic origin of the room frame.
    pub origin: GeoOrigin,
    /// Largest mission accepted, items.
    pub max_mission_items: u16,
    /// The room's walls and ceiling: every target keeps inside them.
    pub room: limits::RoomBounds,
}

impl Default for VehicleConfig {
    fn default() -> Self {
        Self {
            system_id: 1,
            component_id: 1,
            origin: GeoOrigin::default(),
            max_mission_items: 1000,
            room: limits::RoomBounds::default(),
        }
    }
}

/// What the vehicle knows of its state at one control step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepInput {
    /// The pose estimate.
    pub pose: PoseEstimate,
    /// The localization is healthy (a valid fix within its timeout).
    pub pose_valid: bool,
    /// Roll and pitch, rad (from the IMU or the simulator; 0 if unknown).
    pub roll_rad: f64,
    /// Pitch, rad.
    pub pitch_rad: f64,
    /// Roll and pitch rates, rad/s.
    pub roll_rate_radps: f64,
    /// Pitch rate, rad/s.
    pub pitch_rate_radps: f64,
    /// Last laser range, m, if fresh.
    pub laser_range_m: Option<f64>,
    /// Laser min/max range, m.
    pub laser_limits_m: Option<(f64, f64)>,
    /// Battery state from the gondola.
    pub battery: Battery,
    /// The gondola is talking.
    pub gondola_online: bool,
    /// The camera feeding the localization (a pre-flight check).
    pub camera: CameraHealth,
    /// Frame capture to pose, ms, of the newest camera fix; `None` without a camera. Sent as
    /// NAMED_VALUE_FLOAT `LOC_LAT_MS` at 1 Hz.
    pub localization_latency_ms: Option<f32>,
}

/// One inertial sample from the gondola (its SCALED_IMU): ATTITUDE goes out with these, at
/// the IMU's rate, between control steps.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ImuSample {
    /// The gondola's timestamp of the sample, ms since its boot: ATTITUDE is paced on these, so
    /// samples that arrive together (a serial burst, one simulator step) still count apart.
    pub time_boot_ms: u32,
    /// Roll from the accelerometer's gravity direction, rad.
    pub roll_rad: f64,
    /// Pitch, rad.
    pub pitch_rad: f64,
    /// Gyro roll rate, rad/s.
    pub roll_rate_radps: f64,
    /// Gyro pitch rate, rad/s.
    pub pitch_rate_radps: f64,
    /// Gyro yaw rate, rad/s (carries the heading forward from the last control step).
    pub yaw_rate_radps: f64,
}

/// IMU samples older than this (arrival time) hand ATTITUDE back to the control step.
pub const IMU_STALE: Duration = Duration::from_millis(250);

/// Paces ATTITUDE on the IMU's own clock.
#[derive(Clone, Copy, Debug)]
struct ImuPacer {
    last_sample_ms: u32,
    /// The samples' clock, ms, unwrapped (gaps over 1 s and jumps back restart the phase).
    clock_ms: f64,
    /// Sample period, ms (moving average; 0 until two samples were seen).
    period_ms: f64,
    /// When the next ATTITUDE is due on `clock_ms`.
    next_due_ms: f64,
    /// Arrival of the last sample.
    last_at: Duration,
}

/// The camera as the localization pipeline sees it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum CameraHealth {
    /// Frames arrive and fit the model, or no camera is in use (simulated truth localization).
    #[default]
    Ok,
    /// No frame for longer than the camera timeout (or the source ended).
    NoFrames,
    /// Frames arrive but do not fit the model: their aspect ratio differs from the model's
    /// input (`[width, height]`, pixels, both).
    WrongSize {
        /// Camera frame size.
        frame_px: [u32; 2],
        /// The model's input size.
        model_px: [u32; 2],
    },
}

impl std::fmt::Display for CameraHealth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CameraHealth::Ok => write!(f, "camera ok"),
            CameraHealth::NoFrames => write!(f, "no camera frames"),
            CameraHealth::WrongSize { frame_px, model_px } => write!(
                f,
                "camera {}x{} but model for {}x{}",
                frame_px[0], frame_px[1], model_px[0], model_px[1]
            ),
        }
    }
}

/// What a [`VehicleEvent::Persist`] asks the driver to write to the state directory.
#[derive(Clone, Debug, PartialEq)]
pub enum PersistRequest {
    /// A mission, fence or rally plan was replaced.
    Plan {
        /// Which plan.
        mission_type: MissionType,
        /// Its new content.
        plan: missions::StoredPlan,
    },
    /// A parameter changed: every parameter's value by name.
    Params(BTreeMap<String, f64>),
}

/// Things the driver may want to act on.
#[derive(Clone, Debug, PartialEq)]
pub enum VehicleEvent {
    /// Write this to the state directory, then call [`Vehicle::persisted`] with `token`: the
    /// acknowledgement of the change (MISSION_ACK, PARAM_VALUE) is held until then. Tokens
    /// increase; a driver without a state directory confirms at once.
    Persist {
        /// Names this request in [`Vehicle::persisted`].
        token: u64,
        /// What to write.
        request: PersistRequest,
    },
    /// The mode changed.
    ModeChanged(VehicleMode),
    /// Armed (true) or disarmed (false).
    Armed(bool),
    /// A mission item was reached.
    ItemReached(u16),
    /// The current mission item changed.
    CurrentItem(u16),
    /// The mission finished.
    MissionComplete,
    /// Landed (and disarmed).
    Landed,
    /// A message for people (also sent as STATUSTEXT).
    Text(MavSeverity, String),
}

/// Spacing of the parameter stream that answers PARAM_REQUEST_LIST (500 parameters/s).
pub const PARAM_STREAM_INTERVAL: Duration = Duration::from_millis(2);
/// Most parameters one call of [`Vehicle::handle_timeout`] sends.
pub const PARAM_STREAM_BURST: usize = 8;
/// Most messages the outbox holds: past it, input is shed (counted in
/// [`Vehicle::shed_messages`]) until the driver drains [`Vehicle::poll_transmit`].
pub const OUTBOX_LIMIT: usize = 2048;

/// A takeoff has reached its height when within this of it, m.
pub const TAKEOFF_REACHED_M: f64 = 0.1;

#[derive(Clone, Copy, Debug)]
struct ParamStream {
    next_index: u16,
    next_at: Duration,
}

#[derive(Clone, Copy, Debug)]
struct ManualInput {
    x: f64,
    z: f64,
    r: f64,
    at: Duration,
}

/// The vehicle state machine.
#[derive(Debug)]
pub struct Vehicle {
    config: VehicleConfig,
    settings: Settings,
    autopilot: Autopilot,
    manual: bool,
    manual_input: Option<ManualInput>,
    missions: MissionServer,
    schedule: Schedule,
    outbox: VecDeque<MavMessage>,
    events: VecDeque<VehicleEvent>,
    boot: Option<Duration>,
    now: Duration,
    last_input: StepInput,
    last_output: ControlOutput,
    /// When the last ground-station heartbeat arrived (`now` of [`Vehicle::handle_message`]);
    /// `None` until the first. The one record of GCS liveness: the GCS-loss failsafe reads it.
    last_gcs_heartbeat: Option<Duration>,
    gcs_failsafe_active: bool,
    localization_lost_since: Option<Duration>,
    localization_failsafe_active: bool,
    guided_setpoint_at: Option<Duration>,
    guided_streaming: bool,
    command_cache: BTreeMap<(u8, u8, u16), (MavResult, Duration)>,
    mission_current_sent: Option<(u16, u16)>,
    home_sent: bool,
    pending_before_command: usize,
    fence: Option<missions::Geofence>,
    fence_breached: bool,
    /// Where a takeoff climbs to (NED, m) while the vehicle reports AUTO_TAKEOFF; cleared when
    /// it gets there (then Hold, as PX4 loiters after a takeoff) or anything else takes over.
    takeoff_target_ned_m: Option<[f64; 3]>,
    /// ATTITUDE on IMU samples, once they arrive.
    imu: Option<ImuPacer>,
    /// The last control step's time.
    last_step_at: Duration,
    /// Simulated seconds per wall-clock second of the peers (see
    /// [`Vehicle::set_peer_clock_scale`]); 1 on real hardware.
    peer_clock_scale: f64,
    durability: durable::Durability,
    param_stream: Option<ParamStream>,
    shed_messages: u64,
    battery_level: BatteryLevel,
    gondola_heard: bool,
    gondola_silent: bool,
}

/// How far the battery failsafe has gone this flight.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum BatteryLevel {
    Ok,
    Warned,
    Critical,
}

impl Vehicle {
    /// A disarmed vehicle in hold with no mission.
    pub fn new(config: VehicleConfig, settings: Settings) -> Self {
        let durability = durable::Durability::new(&settings);
        let pose_interval = Duration::from_secs_f64(1.0 / settings.pose_rate_hz.clamp(1.0, 100.0));
        let missions = MissionServer::new(
            config.system_id,
            config.component_id,
            TransferConfig {
                max_items: config.max_mission_items,
                ..TransferConfig::default()
            },
        );
        Self {
            autopilot: Autopilot::new(settings.autopilot.clone()),
            config,
            settings,
            manual: false,
            manual_input: None,
            missions,
            schedule: Schedule::new(pose_interval),
            outbox: VecDeque::new(),
            events: VecDeque::new(),
            boot: None,
            now: Duration::ZERO,
            last_input: StepInput::default(),
            last_output: ControlOutput::default(),
            last_gcs_heartbeat: None,
            gcs_failsafe_active: false,
            localization_lost_since: None,
            localization_failsafe_active: false,
            guided_setpoint_at: None,
            guided_streaming: false,
            command_cache: BTreeMap::new(),
            mission_current_sent: None,
            home_sent: false,
            pending_before_command: 0,
            fence: None,
            fence_breached: false,
            takeoff_target_ned_m: None,
            imu: None,
            last_step_at: Duration::ZERO,
            peer_clock_scale: 1.0,
            durability,
            param_stream: None,
            shed_messages: 0,
            battery_level: BatteryLevel::Ok,
            gondola_heard: false,
            gondola_silent: false,
        }
    }

    /// The configuration.
    pub fn config(&self) -> &VehicleConfig {
        &self.config
    }

    /// The parameter-backed settings.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// The autopilot.
    pub fn autopilot(&self) -> &Autopilot {
        &self.autopilot
    }

    /// The mission protocol server (stored plans).
    pub fn missions(&self) -> &MissionServer {
        &self.missions
    }

    /// The mode as reported.
    pub fn mode(&self) -> VehicleMode {
        if self.manual {
            VehicleMode::Manual
        } else if self.takeoff_target_ned_m.is_some() && self.autopilot.mode() == Mode::Guided {
            VehicleMode::Takeoff
        } else {
            VehicleMode::Auto(self.autopilot.mode())
        }
    }

    /// The last control step's output (PID terms, target).
    pub fn last_output(&self) -> &ControlOutput {
        &self.last_output
    }

    /// When the last ground-station heartbeat (a HEARTBEAT of `MAV_TYPE_GCS` that reached
    /// [`Vehicle::handle_message`]; with signing on, the link driver passes only verified
    /// frames) arrived, on the `now` scale of the driver; `None`: none yet. The GCS-loss
    /// failsafe counts its timeout from here.
    pub fn last_gcs_heartbeat(&self) -> Option<Duration> {
        self.last_gcs_heartbeat
    }

    /// Milliseconds since the vehicle's first step (MAVLink time_boot_ms).
    pub fn time_boot_ms(&self) -> u32 {
        self.now
            .saturating_sub(self.boot.unwrap_or(self.now))
            .as_millis() as u32
    }

    /// Loads a stored plan (at start-up, from the state directory or a mission file).
    pub fn load_plan(
        &mut self,
        mission_type: MissionType,
        plan: missions::StoredPlan,
    ) -> Result<(), (u16, MavMissionResult)> {
        self.missions.set_plan(mission_type, plan)?;
        self.durability
            .plan_loaded(mission_type, self.missions.plan(mission_type));
        self.apply_plan(mission_type);
        Ok(())
    }

    /// Starts the loaded mission as if a GCS had armed and sent MISSION_START (the built-in
    /// experiment of `blimp sim`).
    pub fn arm_and_start(&mut self) -> Result<(), String> {
        let pose = self.last_input.pose;
        if let Some(reason) = self.arming_refusal() {
            return Err(reason);
        }
        self.autopilot.arm(&pose);
        self.autopilot
            .start_mission(None)
            .map_err(|e| e.to_string())?;
        self.events.push_back(VehicleEvent::Armed(true));
        self.mode_changed();
        Ok(())
    }

    /// Messages from ground stations not handled because the outbox was full
    /// ([`OUTBOX_LIMIT`]).
    pub fn shed_messages(&self) -> u64 {
        self.shed_messages
    }

    /// Next message for the ground stations.
    pub fn poll_transmit(&mut self) -> Option<MavMessage> {
        self.outbox.pop_front()
    }

    /// Next event for the driver.
    pub fn poll_event(&mut self) -> Option<VehicleEvent> {
        self.events.pop_front()
    }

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
    fn stream_params(&mut self, now: Duration) {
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

    /// One control step: failsafes, autopilot (or manual), telemetry. Returns the motor
    /// commands for the gondola.
    pub fn step(&mut self, now: Duration, input: &StepInput) -> [f32; 4] {
        if self.boot.is_none() {
            self.boot = Some(now);
        }
        self.now = self.now.max(now);
        self.last_input = *input;
        self.last_step_at = now;
        self.handle_timeout(now);
        self.failsafes(now, input);
        if self.imu.is_some() && !self.imu_driven(now) {
            // The IMU went quiet: ATTITUDE comes with the control step again.
            self.imu = None;
            self.schedule
                .set_fastest(ids::ATTITUDE, telemetry::FASTEST_INTERVAL);
        }

        let controls = if self.manual {
            self.manual_controls(now)
        } else {
            let out = self.autopilot.update(now, &input.pose);
            for e in out.events.clone() {
                self.autopilot_event(e);
            }
            let c = out.controls;
            self.last_output = out;
            c
        };
        self.takeoff_progress(input);
        self.telemetry(now, input);
        controls
    }

    /// How many of the vehicle's seconds pass per second of its peers' (ground stations,
    /// setpoint streams, sticks) clock: 1 on real hardware, the achieved simulation speed in
    /// the simulator, whose vehicle runs on simulated time while the ground stations run on
    /// the wall clock. The timeouts that judge a peer's silence (GCS_TIMEOUT, the guided
    /// setpoint timeout, MANUAL_CONTROL's 0.5 s) are stretched by it, so a 1 Hz heartbeat is
    /// not "lost" at `--speed 5`. Values outside 0.01..=1000 (and NaN) are clamped there.
    pub fn set_peer_clock_scale(&mut self, sim_per_wall: f64) {
        self.peer_clock_scale = if sim_per_wall.is_nan() {
            1.0
        } else {
            sim_per_wall.clamp(0.01, 1000.0)
        };
    }

    /// An IMU sample from the gondola: ATTITUDE goes out with it when due (at the requested
    /// interval, no faster than the samples come), roll and pitch from the sample, the heading
    /// from the last control step carried forward by the gyro. Collect the message with
    /// [`Vehicle::poll_transmit`].
    pub fn imu_sample(&mut self, now: Duration, sample: &ImuSample) {
        self.now = self.now.max(now);
        let t = sample.time_boot_ms;
        let mut p = self.imu.unwrap_or(ImuPacer {
            last_sample_ms: t,
            clock_ms: 0.0,
            period_ms: 0.0,
            next_due_ms: 0.0,
            last_at: now,
        });
        let dt = t.wrapping_sub(p.last_sample_ms);
        if (1..=1000).contains(&dt) {
            let dt = f64::from(dt);
            p.clock_ms += dt;
            p.period_ms = if p.period_ms == 0.0 {
                dt
            } else {
                0.9 * p.period_ms + 0.1 * dt
            };
        } else if dt != 0 {
            // A gap, or the gondola restarted: a new phase.
            p.clock_ms += p.period_ms.max(1.0);
            p.next_due_ms = p.clock_ms;
        }
        p.last_sample_ms = t;
        p.last_at = now;
        self.imu = Some(p);
        if p.period_ms == 0.0 {
            return;
        }
        // The limit follows the IMU's period (kept within 5 ms .. the control period; moved
        // only when it changes by more than 2 %, so GET_MESSAGE_INTERVAL is steady).
        let period = Duration::from_secs_f64(p.period_ms / 1e3)
            .clamp(Duration::from_millis(5), telemetry::FASTEST_INTERVAL);
        let fastest = self.schedule.fastest(ids::ATTITUDE).unwrap_or(period);
        if (period.as_secs_f64() - fastest.as_secs_f64()).abs() > 0.02 * fastest.as_secs_f64() {
            self.schedule.set_fastest(ids::ATTITUDE, period);
        }
        let Some(interval) = self.schedule.interval(ids::ATTITUDE) else {
            return;
        };
        let interval_ms = interval.as_secs_f64() * 1e3;
        if p.next_due_ms + interval_ms < p.clock_ms {
            p.next_due_ms = p.clock_ms; // after a gap: no burst
        }
        if p.clock_ms + p.period_ms / 2.0 < p.next_due_ms {
            self.imu = Some(p);
            return;
        }
        p.next_due_ms += interval_ms;
        self.imu = Some(p);
        let pose = self.last_input.pose;
        let since_step = now
            .saturating_sub(self.last_step_at)
            .as_secs_f64()
            .min(0.25);
        let yaw = autopilot::wrap_pi(pose.yaw_rad + sample.yaw_rate_radps * since_step);
        self.outbox.push_back(MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: self.time_boot_ms(),
            roll: sample.roll_rad as f32,
            pitch: sample.pitch_rad as f32,
            yaw: yaw as f32,
            rollspeed: sample.roll_rate_radps as f32,
            pitchspeed: sample.pitch_rate_radps as f32,
            yawspeed: sample.yaw_rate_radps as f32,
        }));
    }

    /// ATTITUDE goes out with IMU samples (they arrive, and the last is fresh).
    fn imu_driven(&self, now: Duration) -> bool {
        self.imu
            .is_some_and(|p| p.period_ms > 0.0 && now.saturating_sub(p.last_at) <= IMU_STALE)
    }

    /// A takeoff ends at its height (within [`TAKEOFF_REACHED_M`]): Hold there. Anything that
    /// took the vehicle out of guided flight ended it already.
    fn takeoff_progress(&mut self, input: &StepInput) {
        let Some(target) = self.takeoff_target_ned_m else {
            return;
        };
        if self.manual || self.autopilot.mode() != Mode::Guided || !self.autopilot.armed() {
            self.takeoff_target_ned_m = None;
            return;
        }
        if (input.pose.position_ned_m[2] - target[2]).abs() <= TAKEOFF_REACHED_M {
            self.takeoff_target_ned_m = None;
            let _ = self.autopilot.set_mode(Mode::Hold, &input.pose);
            self.text(
                MavSeverity::MAV_SEVERITY_INFO,
                format!("Takeoff complete at {:.2} m: Hold", -target[2]),
            );
            self.mode_changed();
        }
    }

    fn manual_controls(&mut self, now: Duration) -> [f32; 4] {
        if !self.autopilot.armed() {
            return [0.0; 4];
        }
        let input = self
            .manual_input
            .filter(|m| now.saturating_sub(m.at).as_secs_f64() < 0.5 * self.peer_clock_scale);
        let Some(m) = input else { return [0.0; 4] };
        let mixer = &self.settings.autopilot.mixer;
        let max_fwd = mixer.left.max_forward_n + mixer.right.max_forward_n;
        let max_up = mixer.vertical_1.max_forward_n + mixer.vertical_2.max_forward_n;
        let max_yaw = mixer.left.max_forward_n * mixer.lever_arm_m;
        // Sticks: x forward [-1, 1], r yaw [-1, 1], z throttle [0, 1] with 0.5 neutral.
        let demand = Wrench {
            forward_n: m.x.clamp(-1.0, 1.0) * max_fwd,
            up_n: (m.z.clamp(0.0, 1.0) - 0.5) * 2.0 * max_up,
            yaw_nm: m.r.clamp(-1.0, 1.0) * max_yaw,
        };
        mix(mixer, demand).controls
    }

    fn autopilot_event(&mut self, e: ApEvent) {
        match e {
            ApEvent::CurrentItem(seq) => {
                self.schedule.trigger(ids::MISSION_CURRENT, self.now);
                self.events.push_back(VehicleEvent::CurrentItem(seq));
            }
            ApEvent::ItemReached(seq) => {
                self.outbox.push_back(MavMessage::MISSION_ITEM_REACHED(
                    MISSION_ITEM_REACHED_DATA { seq },
                ));
                self.events.push_back(VehicleEvent::ItemReached(seq));
                self.text(
                    MavSeverity::MAV_SEVERITY_INFO,
                    format!("Reached waypoint #{seq}"),
                );
            }
            ApEvent::MissionComplete => {
                self.events.push_back(VehicleEvent::MissionComplete);
                self.text(MavSeverity::MAV_SEVERITY_INFO, "Mission complete".into());
                self.schedule.trigger(ids::MISSION_CURRENT, self.now);
            }
            ApEvent::ModeChanged(_) => self.mode_changed(),
            ApEvent::Landed => {
                self.events.push_back(VehicleEvent::Landed);
                self.events.push_back(VehicleEvent::Armed(false));
                self.text(MavSeverity::MAV_SEVERITY_INFO, "Landed, disarmed".into());
                self.mode_changed();
            }
        }
    }

    fn mode_changed(&mut self) {
        let m = self.mode();
        self.events.push_back(VehicleEvent::ModeChanged(m));
        self.schedule.trigger(ids::HEARTBEAT, self.now);
        self.schedule.trigger(ids::CURRENT_MODE, self.now);
    }

    fn text(&mut self, severity: MavSeverity, text: String) {
        // STATUSTEXT carries 50 characters per chunk; longer texts go in chunks with an id.
        let bytes = text.as_bytes();
        let chunks: Vec<&[u8]> = if bytes.is_empty() {
            vec![&[][..]]
        } else {
            bytes.chunks(50).collect()
        };
        let id = if chunks.len() > 1 {
            (self.now.as_millis() as u16).max(1)
        } else {
            0
        };
        for (i, chunk) in chunks.iter().enumerate() {
            let mut buf = [0u8; 50];
            buf[..chunk.len()].copy_from_slice(chunk);
            self.outbox
                .push_back(MavMessage::STATUSTEXT(STATUSTEXT_DATA {
                    severity,
                    text: buf.into(),
                    id,
                    chunk_seq: i as u8,
                }));
        }
        self.events.push_back(VehicleEvent::Text(severity, text));
    }

    fn send_param(&mut self, p: &params::ParamValue) {
        self.outbox.push_back(param_value(p));
    }

    /// A message for people from the driver (a link lost or back, a disk error): sent as
    /// STATUSTEXT (in 50-character chunks) and as [`VehicleEvent::Text`].
    pub fn announce(&mut self, severity: MavSeverity, text: impl Into<String>) {
        self.text(severity, text.into());
    }

    fn drain_missions(&mut self) {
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
                #[allow(unreachable_patterns)]
                _ => {}
            }
        }
    }

    /// Hands the server's decoded plan of `mission_type` to the autopilot (mission steps,
    /// rally points) or the failsafes (fence).
    fn apply_plan(&mut self, mission_type: MissionType) {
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

    fn arming_refusal(&self) -> Option<String> {
        let i = &self.last_input;
        if !i.gondola_online {
            return Some("gondola silent".into());
        }
        if i.camera != CameraHealth::Ok {
            return Some(i.camera.to_string());
        }
        if !i.pose_valid {
            return Some("no valid localization".into());
        }
        if i.laser_range_m.is_none() {
            return Some("no laser height".into());
        }
        let critical = self.settings.failsafe.battery_critical_pct;
        if let Some(pct) = i.battery.remaining_pct
            && critical > 0.0
            && f64::from(pct) <= critical
        {
            return Some(format!("battery critical ({pct} %)"));
        }
        None
    }

    fn failsafes(&mut self, now: Duration, input: &StepInput) {
        let fs = self.settings.failsafe;
        // GCS link loss: armed, in every mode but a landing or a return (those already end the
        // flight); in auto only with FS_GCS_AUTO.
        if let Some(last) = self.last_gcs_heartbeat {
            let lost =
                now.saturating_sub(last).as_secs_f64() > fs.gcs_timeout_s * self.peer_clock_scale;
            let acts_in_mode = match self.mode() {
                VehicleMode::Auto(Mode::Land | Mode::Return) => false,
                VehicleMode::Auto(Mode::Auto) => fs.gcs_in_auto,
                _ => true,
            };
            if lost && !self.gcs_failsafe_active && self.autopilot.armed() && acts_in_mode {
                self.gcs_failsafe_active = true;
                self.text(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format!(
                        "GCS link lost for {:.1} s: failsafe {:?}",
                        fs.gcs_timeout_s, fs.gcs_action
                    ),
                );
                self.failsafe_action(fs.gcs_action);
            }
        }
        self.battery_failsafe(input);
        self.gondola_failsafe(input);
        // Geofence: a breach while armed triggers the fence action once; back inside re-arms it.
        if let Some(fence) = &self.fence {
            let inside = fence.contains(&self.config.origin, input.pose.position_ned_m);
            if !inside && !self.fence_breached && self.autopilot.armed() && input.pose_valid {
                self.fence_breached = true;
                self.text(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format!("geofence breached: failsafe {:?}", fs.fence_action),
                );
                self.failsafe_action(fs.fence_action);
            } else if inside && self.fence_breached {
                self.fence_breached = false;
                self.text(
                    MavSeverity::MAV_SEVERITY_INFO,
                    "back inside the geofence".into(),
                );
            }
        }
        // Guided setpoint stream loss.
        if self.guided_streaming
            && self.mode() == VehicleMode::Auto(Mode::Guided)
            && let Some(at) = self.guided_setpoint_at
            && now.saturating_sub(at).as_secs_f64() > fs.setpoint_timeout_s * self.peer_clock_scale
        {
            self.guided_streaming = false;
            self.text(
                MavSeverity::MAV_SEVERITY_WARNING,
                "guided setpoints stopped: hold".into(),
            );
            self.failsafe_action(FailsafeAction::Hold);
        }
        // Localization loss.
        if input.pose_valid {
            self.localization_lost_since = None;
            if self.localization_failsafe_active {
                self.localization_failsafe_active = false;
                self.autopilot.set_horizontal_inhibit(false);
                self.text(
                    MavSeverity::MAV_SEVERITY_INFO,
                    "localization regained".into(),
                );
            }
        } else {
            let since = *self.localization_lost_since.get_or_insert(now);
            if !self.localization_failsafe_active
                && now.saturating_sub(since).as_secs_f64() > fs.localization_timeout_s
                && self.autopilot.armed()
            {
                self.localization_failsafe_active = true;
                self.text(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    format!(
                        "no valid localization for {:.1} s: failsafe {:?}",
                        fs.localization_timeout_s, fs.localization_action
                    ),
                );
                self.failsafe_action(fs.localization_action);
            }
        }
    }

    /// Low battery: a warning at FS_BATT_WARN, the action at FS_BATT_CRIT (each once per
    /// flight; the warning again when disarmed and re-armed).
    fn battery_failsafe(&mut self, input: &StepInput) {
        let fs = self.settings.failsafe;
        let Some(pct) = input.battery.remaining_pct.map(f64::from) else {
            return;
        };
        if !self.autopilot.armed() {
            self.battery_level = BatteryLevel::Ok;
            return;
        }
        if self.battery_level == BatteryLevel::Ok
            && fs.battery_warn_pct > 0.0
            && pct <= fs.battery_warn_pct
        {
            self.battery_level = BatteryLevel::Warned;
            self.text(
                MavSeverity::MAV_SEVERITY_WARNING,
                format!("battery low: {pct:.0} % remaining"),
            );
        }
        if self.battery_level != BatteryLevel::Critical
            && fs.battery_critical_pct > 0.0
            && pct <= fs.battery_critical_pct
        {
            self.battery_level = BatteryLevel::Critical;
            self.text(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                format!(
                    "battery critical: {pct:.0} % remaining: failsafe {:?}",
                    fs.battery_action
                ),
            );
            self.failsafe_action(fs.battery_action);
        }
    }

    /// The gondola fell silent (its own watchdog stops the motors after 0.5 s without a
    /// command): say so; once it talks again while armed, run FS_GNDL_ACTION.
    fn gondola_failsafe(&mut self, input: &StepInput) {
        match (self.gondola_silent, input.gondola_online) {
            (false, false) if self.boot.is_some_and(|b| self.now > b) && self.gondola_heard => {
                self.gondola_silent = true;
                self.text(
                    MavSeverity::MAV_SEVERITY_CRITICAL,
                    if self.autopilot.armed() {
                        "gondola silent: motors stopped by its watchdog".to_string()
                    } else {
                        "gondola silent".to_string()
                    },
                );
            }
            (true, true) => {
                self.gondola_silent = false;
                let action = self.settings.failsafe.gondola_action;
                if self.autopilot.armed() {
                    self.text(
                        MavSeverity::MAV_SEVERITY_WARNING,
                        format!("gondola back: failsafe {action:?}"),
                    );
                    self.failsafe_action(action);
                } else {
                    self.text(MavSeverity::MAV_SEVERITY_INFO, "gondola back".into());
                }
            }
            _ => {}
        }
        self.gondola_heard |= input.gondola_online;
    }

    fn failsafe_action(&mut self, action: FailsafeAction) {
        let pose = self.last_input.pose;
        match action {
            FailsafeAction::None => {}
            FailsafeAction::Hold => {
                self.manual = false;
                let _ = self.autopilot.set_mode(Mode::Hold, &pose);
                self.mode_changed();
            }
            FailsafeAction::HoldHeight => {
                self.manual = false;
                let _ = self.autopilot.set_mode(Mode::Hold, &pose);
                self.autopilot.set_horizontal_inhibit(true);
                self.mode_changed();
            }
            FailsafeAction::Land => {
                self.manual = false;
                let _ = self.autopilot.set_mode(Mode::Land, &pose);
                self.mode_changed();
            }
            FailsafeAction::Return => {
                self.manual = false;
                let _ = self.autopilot.set_mode(Mode::Return, &pose);
                self.mode_changed();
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
    fn plan_feasibility(&self) -> limits::PlanFeasibility {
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

    fn telemetry(&mut self, now: Duration, input: &StepInput) {
        let t = self.time_boot_ms();
        let pose = input.pose;
        if self.schedule.take_due(ids::HEARTBEAT, now) {
            self.outbox.push_back(self.heartbeat());
        }
        if self.schedule.take_due(ids::LOCAL_POSITION_NED, now) {
            let [x, y, z] = pose.position_ned_m.map(|v| v as f32);
            let [vx, vy, vz] = pose.velocity_ned_mps.map(|v| v as f32);
            self.outbox
                .push_back(MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: t,
                    x,
                    y,
                    z,
                    vx,
                    vy,
                    vz,
                }));
        }
        if !self.imu_driven(now) && self.schedule.take_due(ids::ATTITUDE, now) {
            self.outbox.push_back(MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: t,
                roll: input.roll_rad as f32,
                pitch: input.pitch_rad as f32,
                yaw: pose.yaw_rad as f32,
                rollspeed: input.roll_rate_radps as f32,
                pitchspeed: input.pitch_rate_radps as f32,
                yawspeed: pose.yaw_rate_radps as f32,
            }));
        }
        if self.schedule.take_due(ids::GLOBAL_POSITION_INT, now) {
            let (lat, lon, alt) = self.config.origin.to_global(pose.position_ned_m);
            let hdg = (pose.yaw_rad.to_degrees().rem_euclid(360.0) * 100.0) as u16;
            let v = pose.velocity_ned_mps;
            self.outbox
                .push_back(MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                    time_boot_ms: t,
                    lat: (lat * 1e7).round() as i32,
                    lon: (lon * 1e7).round() as i32,
                    alt: (alt * 1000.0).round() as i32,
                    relative_alt: (pose.height_m() * 1000.0).round() as i32,
                    vx: (v[0] * 100.0).round() as i16,
                    vy: (v[1] * 100.0).round() as i16,
                    vz: (v[2] * 100.0).round() as i16,
                    hdg,
                }));
        }
        if self.schedule.take_due(ids::HOME_POSITION, now) || !self.home_sent {
            self.home_sent = true;
            self.outbox.push_back(self.home_position());
        }
        if self.schedule.take_due(ids::GPS_GLOBAL_ORIGIN, now) {
            self.outbox.push_back(self.gps_global_origin());
        }
        if self.schedule.take_due(ids::SYS_STATUS, now) {
            self.outbox.push_back(self.sys_status(input));
        }
        if self.schedule.take_due(ids::BATTERY_STATUS, now) {
            self.outbox.push_back(battery_status(&input.battery));
        }
        if self.schedule.take_due(ids::EXTENDED_SYS_STATE, now) {
            self.outbox.push_back(self.extended_sys_state());
        }
        if self.schedule.take_due(ids::CURRENT_MODE, now) {
            self.outbox.push_back(self.current_mode());
        }
        if self.schedule.take_due(ids::DISTANCE_SENSOR, now)
            && let Some(msg) = distance_sensor(t, input)
        {
            self.outbox.push_back(msg);
        }
        if let Some(ms) = input.localization_latency_ms
            && self.schedule.take_due(ids::NAMED_VALUE_FLOAT, now)
        {
            let mut name = [0u8; 10];
            name.copy_from_slice(b"LOC_LAT_MS");
            self.outbox
                .push_back(MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                    time_boot_ms: t,
                    value: ms,
                    name: name.into(),
                }));
        }
        let current = (
            self.autopilot
                .current_item()
                .unwrap_or(self.autopilot.mission_len() as u16),
            self.autopilot.mission_len() as u16,
        );
        if self.mission_current_sent != Some(current) {
            self.schedule.trigger(ids::MISSION_CURRENT, now);
        }
        if self.schedule.take_due(ids::MISSION_CURRENT, now) {
            self.mission_current_sent = Some(current);
            self.outbox.push_back(self.mission_current());
        }
    }

    fn heartbeat(&self) -> MavMessage {
        let armed = self.autopilot.armed();
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
        match self.mode() {
            VehicleMode::Manual => base |= MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
            VehicleMode::Auto(Mode::Guided) => base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED,
            VehicleMode::Auto(_) | VehicleMode::Takeoff => {
                base |= MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED
                    | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED
            }
        }
        if armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let system_status = if self.gcs_failsafe_active
            || self.localization_failsafe_active
            || self.gondola_silent
            || self.battery_level == BatteryLevel::Critical
        {
            MavState::MAV_STATE_CRITICAL
        } else if armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        };
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.mode().custom_mode(),
            mavtype: MavType::MAV_TYPE_AIRSHIP,
            autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
            base_mode: base,
            system_status,
            mavlink_version: 3,
        })
    }

    fn home_position(&self) -> MavMessage {
        let home = self.autopilot.home_ned_m();
        let (lat, lon, alt) = self.config.origin.to_global(home);
        MavMessage::HOME_POSITION(HOME_POSITION_DATA {
            latitude: (lat * 1e7).round() as i32,
            longitude: (lon * 1e7).round() as i32,
            altitude: (alt * 1000.0).round() as i32,
            x: home[0] as f32,
            y: home[1] as f32,
            z: home[2] as f32,
            q: [1.0, 0.0, 0.0, 0.0],
            approach_x: 0.0,
            approach_y: 0.0,
            approach_z: 0.0,
            time_usec: u64::from(self.time_boot_ms()) * 1000,
        })
    }

    fn gps_global_origin(&self) -> MavMessage {
        let o = self.config.origin;
        MavMessage::GPS_GLOBAL_ORIGIN(GPS_GLOBAL_ORIGIN_DATA {
            latitude: (o.lat_deg * 1e7).round() as i32,
            longitude: (o.lon_deg * 1e7).round() as i32,
            altitude: (o.alt_amsl_m * 1000.0).round() as i32,
            time_usec: u64::from(self.time_boot_ms()) * 1000,
        })
    }

    fn sys_status(&self, input: &StepInput) -> MavMessage {
        let present = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_LASER_POSITION
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_BATTERY
            | MavSysStatusSensor::MAV_SYS_STATUS_GEOFENCE
            | MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
        let mut health = present;
        // The geofence is always on (the room's walls and ceiling, GF_MAX_HGT, and the
        // uploaded fence if any); unhealthy while the uploaded fence is breached. Without the
        // bit MAVProxy reports a "fence breach" at connect.
        if self.fence_breached {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_GEOFENCE);
        }
        // What MAVSDK's `is_armable` and QGC's "Ready To Fly" read: healthy exactly when
        // arming would succeed.
        if self.arming_refusal().is_some() {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK);
        }
        if input.laser_range_m.is_none() {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_LASER_POSITION);
        }
        if !input.pose_valid || input.camera != CameraHealth::Ok {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION);
        }
        if !input.gondola_online {
            health.remove(MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS);
        }
        let b = input.battery;
        MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present: present,
            onboard_control_sensors_enabled: present,
            onboard_control_sensors_health: health,
            load: 0,
            voltage_battery: b.voltage_v.map_or(u16::MAX, |v| {
                (v * 1000.0).round().clamp(0.0, 65534.0) as u16
            }),
            current_battery: b
                .current_a
                .map_or(-1, |a| (a * 100.0).round().clamp(0.0, 32767.0) as i16),
            drop_rate_comm: 0,
            errors_comm: 0,
            errors_count1: 0,
            errors_count2: 0,
            errors_count3: 0,
            errors_count4: 0,
            battery_remaining: b.remaining_pct.map_or(-1, |p| p.min(100) as i8),
            onboard_control_sensors_present_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_enabled_extended: MavSysStatusSensorExtended::empty(),
            onboard_control_sensors_health_extended: MavSysStatusSensorExtended::empty(),
        })
    }

    fn extended_sys_state(&self) -> MavMessage {
        let landed_state = if !self.autopilot.armed() {
            MavLandedState::MAV_LANDED_STATE_ON_GROUND
        } else if self.mode() == VehicleMode::Auto(Mode::Land) {
            MavLandedState::MAV_LANDED_STATE_LANDING
        } else if self.mode() == VehicleMode::Takeoff {
            MavLandedState::MAV_LANDED_STATE_TAKEOFF
        } else {
            MavLandedState::MAV_LANDED_STATE_IN_AIR
        };
        MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state,
        })
    }

    fn current_mode(&self) -> MavMessage {
        let m = self.mode();
        MavMessage::CURRENT_MODE(CURRENT_MODE_DATA {
            custom_mode: m.custom_mode(),
            standard_mode: standard_mode(m.standard_mode()),
            intended_custom_mode: m.custom_mode(),
        })
    }

    fn mission_current(&self) -> MavMessage {
        let total = self.autopilot.mission_len() as u16;
        let seq = self.autopilot.current_item().unwrap_or(total);
        let mission_state = if total == 0 {
            MissionState::MISSION_STATE_NO_MISSION
        } else if self.autopilot.current_item().is_none() {
            MissionState::MISSION_STATE_COMPLETE
        } else if self.mode() == VehicleMode::Auto(Mode::Auto) && self.autopilot.armed() {
            if self.autopilot.paused() {
                MissionState::MISSION_STATE_PAUSED
            } else {
                MissionState::MISSION_STATE_ACTIVE
            }
        } else {
            MissionState::MISSION_STATE_NOT_STARTED
        };
        MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
            seq,
            total,
            mission_state,
            mission_mode: u8::from(self.mode() == VehicleMode::Auto(Mode::Auto)),
            mission_id: self.missions.plan(MissionType::Mission).opaque_id,
            fence_id: self.missions.plan(MissionType::Fence).opaque_id,
            rally_points_id: self.missions.plan(MissionType::Rally).opaque_id,
        })
    }
}

fn param_value(p: &params::ParamValue) -> MavMessage {
    MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
        param_value: p.wire_value,
        param_count: params::count(),
        param_index: p.index,
        param_id: p.name.into(),
        param_type: p.param_type,
    })
}

fn standard_mode(n: u8) -> MavStandardMode {
    match n {
        1 => MavStandardMode::MAV_STANDARD_MODE_POSITION_HOLD,
        5 => MavStandardMode::MAV_STANDARD_MODE_SAFE_RECOVERY,
        6 => MavStandardMode::MAV_STANDARD_MODE_MISSION,
        7 => MavStandardMode::MAV_STANDARD_MODE_LAND,
        8 => MavStandardMode::MAV_STANDARD_MODE_TAKEOFF,
        _ => MavStandardMode::MAV_STANDARD_MODE_NON_STANDARD,
    }
}

fn battery_status(b: &Battery) -> MavMessage {
    let mut voltages = [u16::MAX; 10];
    if let Some(v) = b.voltage_v {
        voltages[0] = (v * 1000.0).round().clamp(0.0, 65534.0) as u16;
    }
    MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
        current_consumed: -1,
        energy_consumed: -1,
        temperature: i16::MAX,
        voltages,
        current_battery: b
            .current_a
            .map_or(-1, |a| (a * 100.0).round().clamp(0.0, 32767.0) as i16),
        id: 0,
        battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
        mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
        battery_remaining: b.remaining_pct.map_or(-1, |p| p.min(100) as i8),
        time_remaining: 0,
        charge_state: MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_OK,
        voltages_ext: [0; 4],
        mode: MavBatteryMode::MAV_BATTERY_MODE_UNKNOWN,
        fault_bitmask: MavBatteryFault::empty(),
    })
}

fn distance_sensor(time_boot_ms: u32, input: &StepInput) -> Option<MavMessage> {
    let (min_m, max_m) = input.laser_limits_m?;
    let current = input
        .laser_range_m
        .map_or(u16::MAX, |r| (r * 100.0).round().clamp(0.0, 65534.0) as u16);
    Some(MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
        time_boot_ms,
        min_distance: (min_m * 100.0).round() as u16,
        max_distance: (max_m * 100.0).round() as u16,
        current_distance: current,
        mavtype: MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
        id: 0,
        orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
        covariance: 0,
        horizontal_fov: 0.0,
        vertical_fov: 0.0,
        quaternion: [0.0; 4],
        signal_quality: if input.laser_range_m.is_some() {
            100
        } else {
            0
        },
    }))
}
