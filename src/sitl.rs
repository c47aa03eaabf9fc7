//! Software in the loop: the simulated gondola (plant, laser, battery, microcontroller) wired to
//! the real bridge (gondola client, estimator, vehicle services, GCS endpoints), in lock-step
//! on the simulation clock. The gondola link carries real MAVLink 2 frames through an
//! in-process byte pipe, so the bridge sees exactly what a serial or UDP gondola would send.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use autopilot::{Estimator, Fix, PoseEstimate, wrap_pi};
use link::endpoint::EndpointSpec;
use link::frame::{FrameDecoder, encode};
use link::gondola::{GondolaClient, GondolaLinkConfig};
use link::router::GcsLinks;
use link::store::StateDir;
use link::tlog::TlogWriter;
use link::vehicle::{StepInput, Vehicle, VehicleEvent, params};
use mavlink::MavHeader;
use missions::MissionType;

use crate::config::Config;
use crate::localization::{LocalizationMode, Localizer, TruthLocalizer};
use crate::report::{FlightLog, Sample};

/// Control and pose rate, Hz (the paper's camera rate).
pub const CONTROL_RATE_HZ: f64 = 30.0;

/// How fast simulated time runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Speed {
    /// Simulated seconds per wall-clock second.
    Factor(f64),
    /// As fast as the CPU allows.
    Max,
}

impl std::str::FromStr for Speed {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "max" {
            return Ok(Speed::Max);
        }
        match s.parse::<f64>() {
            Ok(f) if f > 0.0 && f.is_finite() => Ok(Speed::Factor(f)),
            _ => Err(format!(
                "speed must be a positive number or `max`, got {s:?}"
            )),
        }
    }
}

/// Everything a SITL run needs.
#[derive(Clone, Debug)]
pub struct SitlOptions {
    /// Configuration (file plus defaults).
    pub config: Config,
    /// Seed of every random generator (wind, laser, localization noise).
    pub seed: u64,
    /// Time factor.
    pub speed: Speed,
    /// GCS endpoints.
    pub mavlink: Vec<EndpointSpec>,
    /// Telemetry log.
    pub tlog: Option<PathBuf>,
    /// State directory (mission, parameters).
    pub state_dir: Option<PathBuf>,
    /// Where the blimp starts: x, y (m), yaw (rad), on the floor.
    pub start: (f64, f64, f64),
    /// A plan file (QGroundControl .plan or WPL) to load instead of the stored plans.
    pub plan: Option<missions::plan::PlanFile>,
    /// Which localization flies the blimp.
    pub localization: LocalizationMode,
    /// Model file for `raw` and `cnn` (default: the shipped model).
    pub model: Option<PathBuf>,
    /// Zenoh mirror of everything the vehicle sends; `None` for no mirror.
    pub zenoh: Option<link::mirror::MirrorConfig>,
}

/// The wired-up simulation. Drive it with [`Sitl::tick`].
pub struct Sitl {
    gondola: sim::Gondola,
    pipe_to_gondola: FrameDecoder,
    pipe_to_bridge: FrameDecoder,
    client: GondolaClient,
    vehicle: Vehicle,
    gcs: GcsLinks,
    /// Zenoh mirror; dropped with the simulation, withdrawing its liveliness token.
    _mirror: Option<link::mirror::Mirror>,
    localizer: Box<dyn Localizer + Send>,
    estimator: Estimator,
    last_fix_at: Option<Duration>,
    store: Option<StateDir>,
    bridge_seq: u8,
    tick: u64,
    dt: Duration,
    /// Flight record for the report.
    pub log: FlightLog,
    /// Events of the last tick.
    pub events: Vec<VehicleEvent>,
}

impl Sitl {
    /// Builds the simulation: restores the state directory if given and opens the GCS
    /// endpoints.
    pub fn new(opts: &SitlOptions) -> anyhow::Result<Self> {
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
        if let Some(path) = &opts.tlog {
            gcs.set_tlog(
                TlogWriter::create(path)
                    .with_context(|| format!("creating tlog {}", path.display()))?,
            );
        }
        // The Zenoh mirror taps every message the vehicle sends.
        let mirror = match &opts.zenoh {
            Some(z) if z.enabled => {
                match link::mirror::Mirror::start(
                    z,
                    cfg.vehicle.system_id,
                    opts.localization.name(),
                ) {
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
        let (x, y, yaw) = opts.start;
        let gondola = sim::Gondola::new(
            cfg.sim.clone(),
            opts.seed,
            sim::BlimpState::on_floor(x, y, yaw),
        );
        Ok(Self {
            gondola,
            pipe_to_gondola: FrameDecoder::new(),
            pipe_to_bridge: FrameDecoder::new(),
            client: GondolaClient::new(GondolaLinkConfig::default()),
            vehicle,
            gcs,
            _mirror: mirror,
            localizer: match opts.localization {
                LocalizationMode::Truth => {
                    Box::new(TruthLocalizer::new(cfg.localization, opts.seed))
                }
                LocalizationMode::Raw | LocalizationMode::Cnn => {
                    let model = opts
                        .model
                        .clone()
                        .unwrap_or_else(crate::cnn::default_model_path);
                    Box::new(crate::cnn::CnnLocalizer::simulated(&model, opts.seed)?)
                }
            },
            estimator: match opts.localization {
                LocalizationMode::Raw => Estimator::raw(),
                _ => Estimator::new(cfg.estimator),
            },
            last_fix_at: None,
            store,
            bridge_seq: 0,
            tick: 0,
            dt: Duration::from_secs_f64(1.0 / CONTROL_RATE_HZ),
            log: FlightLog::default(),
            events: Vec::new(),
        })
    }

    /// Simulated time.
    pub fn now(&self) -> Duration {
        self.gondola.now()
    }

    /// The vehicle (state, mode, mission).
    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    /// The vehicle, mutable (to start the built-in mission).
    pub fn vehicle_mut(&mut self) -> &mut Vehicle {
        &mut self.vehicle
    }

    /// The true state of the simulated blimp.
    pub fn truth(&self) -> &sim::BlimpState {
        self.gondola.truth()
    }

    /// The localization source's statistics.
    pub fn localizer_stats(&self) -> crate::localization::LocalizerStats {
        self.localizer.stats()
    }

    /// The GCS endpoints.
    pub fn gcs(&self) -> &GcsLinks {
        &self.gcs
    }

    /// One control period (1/30 s of simulated time).
    pub fn tick(&mut self) -> anyhow::Result<()> {
        self.tick += 1;
        // 1. The plant moves; the gondola reports.
        self.gondola.step(self.dt);
        let now = self.gondola.now();
        while let Some((header, msg)) = self.gondola.poll_transmit() {
            self.pipe_to_bridge.push(&encode(header, &msg));
        }
        while let Some(frame) = self.pipe_to_bridge.next_frame() {
            if let Ok((header, msg)) = frame.decode() {
                self.client.handle_message(now, &header, &msg);
            }
        }
        // 2. Localization fix and laser height into the estimator.
        let truth = *self.gondola.truth();
        let fix = self.localizer.locate(&truth);
        let height = self.client.laser_height_m(now);
        let accepted = self.estimator.update(
            now,
            Fix {
                xy_m: fix.map(|f| [f.x_m, f.y_m]),
                yaw_rad: fix.map(|f| f.yaw_rad),
                height_m: height,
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
        };
        // 3. GCS traffic, then one control step.
        self.gcs
            .poll(now, &mut self.vehicle)
            .context("reading MAVLink endpoints")?;
        let controls = self.vehicle.step(now, &input);
        // 4. Motor command over the gondola link.
        let cmd = self.client.command(now, controls);
        let header = MavHeader {
            system_id: u32::from(self.vehicle.config().system_id),
            component_id: self.vehicle.config().component_id,
            sequence: self.bridge_seq,
        };
        self.bridge_seq = self.bridge_seq.wrapping_add(1);
        self.pipe_to_gondola.push(&encode(header, &cmd));
        while let Some(frame) = self.pipe_to_gondola.next_frame() {
            if let Ok((h, m)) = frame.decode() {
                self.gondola.handle_message(&h, &m);
            }
        }
        if let Err(e) = self.gcs.flush_vehicle(&mut self.vehicle) {
            tracing::debug!("sending telemetry: {e}");
        }
        // 5. Events: persistence and the flight log.
        while let Some(ev) = self.vehicle.poll_event() {
            self.persist(&ev);
            self.events.push(ev);
        }
        self.log.push(Sample {
            t_s: now.as_secs_f64(),
            truth_ned_m: truth.position_ned_m,
            truth_yaw_rad: truth.yaw_rad,
            estimate: pose,
            fix_xy_m: fix.map(|f| [f.x_m, f.y_m]),
            fix_yaw_rad: fix.map(|f| f.yaw_rad),
            armed: self.vehicle.autopilot().armed(),
            controls,
        });
        Ok(())
    }

    /// Serves the ground stations between control steps: reads every endpoint, runs protocol
    /// timeouts and sends the answers, at the current simulated time.
    pub fn service_gcs(&mut self) {
        let now = self.gondola.now();
        if let Err(e) = self.gcs.poll(now, &mut self.vehicle) {
            tracing::warn!("reading MAVLink endpoints: {e}");
        }
        self.vehicle.handle_timeout(now);
        if let Err(e) = self.gcs.flush_vehicle(&mut self.vehicle) {
            tracing::debug!("sending: {e}");
        }
        while let Some(ev) = self.vehicle.poll_event() {
            self.persist(&ev);
            self.events.push(ev);
        }
    }

    fn persist(&mut self, ev: &VehicleEvent) {
        let Some(store) = &self.store else { return };
        let result = match ev {
            VehicleEvent::PlanChanged(t) => store.save_plan(*t, self.vehicle.missions().plan(*t)),
            VehicleEvent::ParamsChanged => {
                store.save_params(&params::snapshot(self.vehicle.settings()))
            }
            _ => Ok(()),
        };
        if let Err(e) = result {
            tracing::error!("state directory: {e}");
        }
    }

    /// Flushes the tlog.
    pub fn finish(&mut self) {
        if let Err(e) = self.gcs.flush_tlog() {
            tracing::error!("tlog: {e}");
        }
    }
}

/// Paces a loop on simulated time.
pub struct Pacer {
    speed: Speed,
    start_wall: Instant,
    start_sim: Duration,
}

impl Pacer {
    /// Starts pacing now at simulated time `sim_now`.
    pub fn new(speed: Speed, sim_now: Duration) -> Self {
        Self {
            speed,
            start_wall: Instant::now(),
            start_sim: sim_now,
        }
    }

    /// Waits until the wall clock catches up with `sim_now` (returns at once at max speed, or
    /// if `stop` is set), calling `idle` about every 0.2 ms meanwhile: ground-station traffic
    /// is served between control steps, not once per step.
    pub fn wait(&self, sim_now: Duration, stop: &Arc<AtomicBool>, mut idle: impl FnMut()) {
        let Speed::Factor(f) = self.speed else { return };
        let target = self.start_wall
            + Duration::from_secs_f64(sim_now.saturating_sub(self.start_sim).as_secs_f64() / f);
        loop {
            let now = Instant::now();
            if now >= target || stop.load(Ordering::Relaxed) {
                return;
            }
            idle();
            std::thread::sleep((target - now).min(Duration::from_micros(200)));
        }
    }
}

/// Heading error helper for reports.
pub fn heading_error_rad(estimate: &PoseEstimate, truth_yaw_rad: f64) -> f64 {
    wrap_pi(estimate.yaw_rad - truth_yaw_rad)
}
