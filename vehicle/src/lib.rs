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
mod dispatch;
mod durable;
pub mod failsafe;
pub mod gondola;
pub mod limits;
pub mod modes;
pub mod params;
mod plans;
mod setpoints;
pub mod steps;
pub mod telemetry;

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

use autopilot::{Autopilot, ControlOutput, Event as ApEvent, Mode, PoseEstimate, Wrench, mix};
use mavlink::dialects::common::*;
use missions::{GeoOrigin, MissionServer, MissionType, TransferConfig};
use serde::{Deserialize, Serialize};

use crate::gondola::Battery;
use modes::VehicleMode;
use params::Settings;
use telemetry::{Schedule, ids, param_value};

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
}
