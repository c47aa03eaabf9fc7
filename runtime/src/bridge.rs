//! The bridge proper: gondola client, pose estimator, vehicle services and ground-station links,
//! independent of where the gondola's bytes, the camera fixes and the clock come from. The
//! simulator ([`crate::sitl`]) drives it on simulated time with the simulated gondola;
//! [`crate::fly`] drives it on the wall clock with a real gondola and camera.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use autopilot::{Estimator, Measurement, PoseEstimate};
use link::endpoint::EndpointSpec;
use link::frame::{RawFrame, encode};
use link::router::GcsLinks;
use link::store::StateDir;
use link::store::writer::StateWriter;
use link::tlog::TlogWriter;
use mavlink::MavHeader;
use mavlink::dialects::common::MavMessage;
use missions::MissionType;
use vehicle::gondola::{GondolaClient, GondolaLinkConfig};
use vehicle::{CameraHealth, ImuSample, StepInput, Vehicle, VehicleEvent, params};

use crate::config::Config;
use crate::localization::LocalizationFix;

/// How long [`Bridge::finish`] waits for the state directory.
const FINISH_TIMEOUT: Duration = Duration::from_secs(5);

/// Write confirmations handed to the vehicle per [`Bridge::step`] or
/// [`Bridge::service_gcs`]; the rest wait for the next call (a fraction of a millisecond).
const MAX_CONFIRMS_PER_CALL: usize = 128;

/// What the bridge is built from.
#[derive(Clone, Debug)]
pub struct BridgeOptions {
    /// Configuration (file plus defaults).
    pub config: Config,
    /// GCS endpoints.
    pub mavlink: Vec<EndpointSpec>,
    /// Telemetry log.
    pub tlog: Option<PathBuf>,
    /// State directory (mission, parameters).
    pub state_dir: Option<PathBuf>,
    /// A plan file (QGroundControl .plan or WPL) to load instead of the stored plans.
    pub plan: Option<missions::plan::PlanFile>,
    /// Zenoh mirror of everything the vehicle sends; `None` for no mirror.
    pub zenoh: Option<link::mirror::MirrorConfig>,
    /// The localization's name in the mirror's status ("truth", "raw", "cnn").
    pub localization_name: &'static str,
    /// Fly on the unfiltered fixes (the paper's behaviour) instead of the Kalman filter.
    pub raw_estimator: bool,
}

/// What the localization delivered for one control step.
#[derive(Clone, Copy, Debug, Default)]
pub struct LocalizationInput {
    /// A new fix, if one arrived since the last step.
    pub fix: Option<LocalizationFix>,
    /// The camera's pre-flight state.
    pub camera: CameraHealth,
    /// Frame capture to pose, ms, of the newest camera fix (`None` without a camera).
    pub latency_ms: Option<f64>,
}

/// The result of one control step.
#[derive(Clone, Debug)]
pub struct StepOutput {
    /// The pose estimate the autopilot flew on.
    pub pose: PoseEstimate,
    /// Motor commands, -1..1.
    pub controls: [f32; 4],
    /// The motor command for the gondola, an encoded MAVLink 2 frame.
    pub command_frame: Vec<u8>,
}

/// The wired-up bridge. Feed it gondola frames with [`Bridge::handle_gondola_frame`], step it
/// at the control rate with [`Bridge::step`] and serve the ground stations in between with
/// [`Bridge::service_gcs`]; every call takes the time `now` since start.
pub struct Bridge {
    client: GondolaClient,
    vehicle: Vehicle,
    gcs: GcsLinks,
    /// Zenoh mirror; dropped with the bridge, withdrawing its liveliness token.
    _mirror: Option<link::mirror::Mirror>,
    estimator: Estimator,
    last_fix_at: Option<Duration>,
    /// Writes plans and parameters off the control thread; `None` without a state directory.
    writer: Option<StateWriter>,
    seq: u8,
    /// Events since the caller last drained them.
    pub events: Vec<VehicleEvent>,
}

impl BridgeOptions {
    /// A bridge with no endpoints, no state directory and no mirror, filtering the fixes.
    pub fn new(config: Config) -> Self {
        Self {
            config,
            mavlink: Vec::new(),
            tlog: None,
            state_dir: None,
            plan: None,
            zenoh: None,
            localization_name: "cnn",
            raw_estimator: false,
        }
    }
}

impl Bridge {
    /// Builds the bridge: restores the state directory if given, loads the plan file and opens
    /// the GCS endpoints and the Zenoh mirror.
    pub fn new(opts: &BridgeOptions) -> anyhow::Result<Self> {
        let cfg = &opts.config;
        let mut settings = cfg.settings.clone();
        let store = match &opts.state_dir {
            Some(dir) => Some(
                StateDir::open(dir)
                    .with_context(|| format!("opening state directory {}", dir.display()))?,
            ),
            None => None,
        };
        if let Some(store) = &store {
            match store.load_params() {
                Ok(Some(saved)) => {
                    for e in params::restore(&mut settings, &saved) {
                        tracing::warn!("saved parameter skipped: {e}");
                    }
                }
                Ok(None) => {}
                Err(e) => tracing::error!("{e}"),
            }
        }
        let mut vehicle = Vehicle::new(cfg.vehicle.clone(), settings);
        if let Some(store) = &store {
            for t in [MissionType::Mission, MissionType::Fence, MissionType::Rally] {
                match store.load_plan(t) {
                    Ok(Some(plan)) => {
                        if let Err((seq, e)) = vehicle.load_plan(t, plan) {
                            tracing::error!("stored {t:?} plan rejected at item {seq}: {e:?}");
                        }
                    }
                    Ok(None) => {}
                    Err(e) => tracing::error!("{e}"),
                }
            }
        }
        if let Some(file) = &opts.plan {
            for (t, items) in [
                (MissionType::Mission, &file.mission),
                (MissionType::Fence, &file.fence),
                (MissionType::Rally, &file.rally),
            ] {
                vehicle
                    .load_plan(t, missions::StoredPlan::new(items.clone()))
                    .map_err(|(seq, e)| {
                        anyhow::anyhow!("{t:?} item {seq} of the plan file rejected: {e:?}")
                    })?;
                if let Some(store) = &store
                    && let Err(e) = store.save_plan(t, vehicle.missions().plan(t))
                {
                    tracing::error!("state directory: {e}");
                }
            }
        }
        let mut gcs = GcsLinks::open(
            &opts.mavlink,
            cfg.vehicle.system_id,
            cfg.vehicle.component_id,
        )
        .context("opening MAVLink endpoints")?;
        gcs.enable_signing(&cfg.security.signing_options()?, store.as_ref())
            .context("message signing")?;
        if let Some(path) = &opts.tlog {
            gcs.set_tlog(
                TlogWriter::create(path)
                    .with_context(|| format!("creating tlog {}", path.display()))?,
            );
        }
        // The Zenoh mirror taps every message the vehicle sends.
        let mirror = match &opts.zenoh {
            Some(z) if z.enabled => {
                match link::mirror::Mirror::start(z, cfg.vehicle.system_id, opts.localization_name)
                {
                    Ok(m) => {
                        gcs.add_tap(Box::new(m.tap()));
                        Some(m)
                    }
                    // The default endpoint may be taken (another blimp on this machine): fly
                    // without the mirror. An explicitly configured mirror must start.
                    Err(e) if *z == link::mirror::MirrorConfig::default() => {
                        tracing::warn!(
                            "Zenoh mirror not started on {} ({e}); use --zenoh-listen tcp/127.0.0.1:0 or --no-zenoh",
                            link::mirror::DEFAULT_ENDPOINT
                        );
                        None
                    }
                    Err(e) => return Err(e).context("starting the Zenoh mirror"),
                }
            }
            _ => None,
        };
        Ok(Self {
            client: GondolaClient::new(GondolaLinkConfig::default()),
            vehicle,
            gcs,
            _mirror: mirror,
            estimator: if opts.raw_estimator {
                Estimator::raw()
            } else {
                Estimator::new(cfg.estimator)
            },
            last_fix_at: None,
            writer: store
                .map(StateWriter::spawn)
                .transpose()
                .context("starting the state directory writer")?,
            seq: 0,
            events: Vec::new(),
        })
    }

    /// The vehicle (state, mode, mission).
    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    /// The vehicle, mutable (to start the built-in mission).
    pub fn vehicle_mut(&mut self) -> &mut Vehicle {
        &mut self.vehicle
    }

    /// The GCS endpoints.
    pub fn gcs(&self) -> &GcsLinks {
        &self.gcs
    }

    /// The gondola as last heard.
    pub fn gondola(&self) -> &GondolaClient {
        &self.client
    }

    /// A frame from the gondola link; undecodable frames are counted by the caller's decoder
    /// and dropped here with a debug line.
    pub fn handle_gondola_frame(&mut self, now: Duration, frame: &RawFrame) {
        match frame.decode() {
            Ok((header, msg)) => {
                self.client.handle_message(now, &header, &msg);
                if let MavMessage::SCALED_IMU(imu) = &msg {
                    self.imu_sample(now, imu.time_boot_ms);
                }
            }
            Err(e) => tracing::debug!("gondola link: undecodable frame: {e}"),
        }
    }

    /// ATTITUDE at the IMU's rate: the vehicle decides whether this sample is due.
    fn imu_sample(&mut self, now: Duration, time_boot_ms: u32) {
        let (roll_rad, pitch_rad) = self.client.tilt_rad().unwrap_or((0.0, 0.0));
        let gyro = self.client.gyro().unwrap_or_default();
        self.vehicle.imu_sample(
            now,
            &ImuSample {
                time_boot_ms,
                roll_rad,
                pitch_rad,
                roll_rate_radps: gyro.p_radps,
                pitch_rate_radps: gyro.q_radps,
                yaw_rate_radps: gyro.r_radps,
            },
        );
        // Out now rather than with the next control step.
        self.gcs.flush_vehicle(&mut self.vehicle);
    }

    /// One control period: the fix (if any) and the laser height into the estimator, ground
    /// station traffic, one vehicle step, telemetry out. Returns the motor command to send.
    /// Cannot fail: endpoint errors are counted and logged by the links (see
    /// [`link::router`]), and ground-station work is bounded per call.
    pub fn step(&mut self, now: Duration, localization: LocalizationInput) -> StepOutput {
        let fix = localization.fix;
        let height = self.client.laser_height_m(now);
        let accepted = self.estimator.update(
            now,
            Measurement {
                xy_m: fix.map(|f| [f.x_m, f.y_m]),
                yaw_rad: fix.map(|f| f.yaw_rad),
                height_m: height,
                yaw_rate_radps: self.client.heading_rate_radps(now),
            },
        );
        if accepted[0] && accepted[1] {
            self.last_fix_at = Some(now);
        }
        let pose = self.estimator.estimate(now);
        let timeout = self.vehicle.settings().failsafe.localization_timeout_s;
        let pose_valid = self.estimator.initialised()
            && self
                .last_fix_at
                .is_some_and(|t| now.saturating_sub(t).as_secs_f64() <= timeout);
        let (roll, pitch) = self.client.tilt_rad().unwrap_or((0.0, 0.0));
        let gyro = self.client.gyro().unwrap_or_default();
        let input = StepInput {
            pose,
            pose_valid,
            roll_rad: roll,
            pitch_rad: pitch,
            roll_rate_radps: gyro.p_radps,
            pitch_rate_radps: gyro.q_radps,
            laser_range_m: self.client.laser(now).map(|l| l.range_m),
            laser_limits_m: self.client.laser_limits_m(),
            battery: self.client.battery(),
            gondola_online: self.client.online(now),
            camera: localization.camera,
            localization_latency_ms: localization.latency_ms.map(|ms| ms as f32),
        };
        self.gcs.poll(now, &mut self.vehicle);
        let controls = self.vehicle.step(now, &input);
        // The thrust just commanded drives the estimator's motion model until the next step.
        let mixer = &self.vehicle.settings().autopilot.mixer;
        self.estimator.set_forward_thrust(
            now,
            mixer.left.thrust_n(f64::from(controls[0]))
                + mixer.right.thrust_n(f64::from(controls[1])),
        );
        self.confirm_writes();
        let cmd = self.client.command(now, controls);
        let header = MavHeader {
            system_id: u32::from(self.vehicle.config().system_id),
            component_id: self.vehicle.config().component_id,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        self.gcs.flush_vehicle(&mut self.vehicle);
        self.drain_events();
        StepOutput {
            pose,
            controls,
            command_frame: encode(header, &cmd),
        }
    }

    /// Serves the ground stations between control steps: reads every endpoint, runs protocol
    /// timeouts and sends the answers.
    pub fn service_gcs(&mut self, now: Duration) {
        self.gcs.poll(now, &mut self.vehicle);
        self.vehicle.handle_timeout(now);
        self.confirm_writes();
        self.gcs.flush_vehicle(&mut self.vehicle);
        self.drain_events();
    }

    fn drain_events(&mut self) {
        while let Some(ev) = self.vehicle.poll_event() {
            if let VehicleEvent::Persist { token, request } = &ev {
                match &mut self.writer {
                    Some(w) => w.submit(*token, request.clone()),
                    // No state directory: nothing to wait for.
                    None => self.vehicle.persisted(*token, Ok(())),
                }
            }
            self.events.push(ev);
        }
    }

    /// Hands the writes that reached the disk (or failed) to the vehicle, which releases the
    /// answers that waited for them; never blocks.
    fn confirm_writes(&mut self) {
        let Some(w) = &mut self.writer else { return };
        // A burst of thousands is confirmed a slice per call: the control step is never held
        // up by it.
        for _ in 0..MAX_CONFIRMS_PER_CALL {
            let Some(done) = w.poll() else { break };
            self.vehicle.persisted(done.token, done.result);
        }
    }

    /// Plans and parameters waiting for the state directory.
    pub fn writes_outstanding(&self) -> usize {
        self.writer.as_ref().map_or(0, StateWriter::outstanding)
    }

    /// Waits (at most 5 s) for the state directory's outstanding writes, sends the answers
    /// that waited for them, and flushes the tlog.
    pub fn finish(&mut self) {
        self.drain_events();
        if let Some(w) = self.writer.take() {
            for done in w.finish(FINISH_TIMEOUT) {
                self.vehicle.persisted(done.token, done.result);
            }
            self.gcs.flush_vehicle(&mut self.vehicle);
        }
        if let Err(e) = self.gcs.flush_tlog() {
            tracing::error!("tlog: {e}");
        }
    }
}
