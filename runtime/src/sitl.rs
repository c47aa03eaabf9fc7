//! Software in the loop: the simulated gondola (plant, laser, battery, microcontroller) wired to
//! the real bridge (gondola client, estimator, vehicle services, GCS endpoints), in lock-step
//! on the simulation clock. The gondola link carries real MAVLink 2 frames through an
//! in-process byte pipe, so the bridge sees exactly what a serial or UDP gondola would send.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use autopilot::{PoseEstimate, wrap_pi};
use link::endpoint::EndpointSpec;
use link::frame::{FrameDecoder, encode};
use link::router::GcsLinks;
use vehicle::{CameraHealth, Vehicle, VehicleEvent};

use crate::bridge::{Bridge, BridgeOptions, LocalizationInput};
use crate::config::Config;
use crate::flight_log::{FlightLog, FlightSample};
use crate::localization::{LocalizationMode, Localizer, TruthLocalizer};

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
    /// The room the simulated camera sees (default: the shipped room). Only the camera's
    /// view: the dynamics, the laser's floor and the geofence (`[vehicle.room]`) are the
    /// configuration's.
    pub room: Option<sim::render::Room>,
    /// Zenoh mirror of everything the vehicle sends; `None` for no mirror.
    pub zenoh: Option<link::mirror::MirrorConfig>,
}

impl SitlOptions {
    /// A simulation with nothing outside it: no ground-station endpoint, telemetry log, state
    /// directory, plan file or Zenoh mirror; the shipped model and room; the blimp on the floor
    /// at the origin, as fast as it runs. Tests and benchmarks change what they need with
    /// struct-update syntax.
    pub fn offline(config: Config, seed: u64, localization: LocalizationMode) -> Self {
        Self {
            config,
            seed,
            speed: Speed::Max,
            mavlink: Vec::new(),
            tlog: None,
            state_dir: None,
            start: (0.0, 0.0, 0.0),
            plan: None,
            localization,
            model: None,
            room: None,
            zenoh: None,
        }
    }
}

/// Faults injected into a run (tests of the failsafes): each models a real failure.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Faults {
    /// The gondola link is cut both ways (a dead radio or serial cable): the bridge hears
    /// nothing and the gondola gets no commands (its watchdog stops the motors after 0.5 s).
    pub gondola_link_cut: bool,
    /// The camera sees nothing usable (lens covered, receiver lost): no localization fixes.
    pub camera_blackout: bool,
}

/// The wired-up simulation. Drive it with [`Sitl::tick`].
pub struct Sitl {
    gondola: sim::SimulatedBlimp,
    pipe_to_gondola: FrameDecoder,
    pipe_to_bridge: FrameDecoder,
    bridge: Bridge,
    localizer: Box<dyn Localizer + Send>,
    tick: u64,
    dt: Duration,
    faults: Faults,
    /// Flight record for the report: kept for a report, no CSV file, unless the caller sets
    /// another ([`FlightLog::new`]).
    pub log: FlightLog,
    /// Events since the caller last drained them.
    pub events: Vec<VehicleEvent>,
}

impl Sitl {
    /// Builds the simulation: restores the state directory if given and opens the GCS
    /// endpoints.
    pub fn new(opts: &SitlOptions) -> anyhow::Result<Self> {
        let cfg = &opts.config;
        let bridge = Bridge::new(&BridgeOptions {
            config: cfg.clone(),
            mavlink: opts.mavlink.clone(),
            tlog: opts.tlog.clone(),
            state_dir: opts.state_dir.clone(),
            plan: opts.plan.clone(),
            zenoh: opts.zenoh.clone(),
            localization_name: opts.localization.name(),
            raw_estimator: opts.localization == LocalizationMode::Raw,
        })?;
        let (x, y, yaw) = opts.start;
        let gondola = sim::SimulatedBlimp::new(
            cfg.sim.clone(),
            opts.seed,
            sim::BlimpState::on_floor(x, y, yaw),
        );
        Ok(Self {
            gondola,
            pipe_to_gondola: FrameDecoder::new(),
            pipe_to_bridge: FrameDecoder::new(),
            bridge,
            localizer: match opts.localization {
                LocalizationMode::Truth => {
                    Box::new(TruthLocalizer::new(cfg.localization, opts.seed))
                }
                LocalizationMode::Raw | LocalizationMode::Cnn => {
                    let model = opts
                        .model
                        .clone()
                        .unwrap_or_else(crate::cnn::default_model_path);
                    Box::new(crate::cnn::CnnLocalizer::simulated(
                        &model,
                        opts.room.clone().unwrap_or_default(),
                        opts.seed,
                    )?)
                }
            },
            tick: 0,
            faults: Faults::default(),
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
        self.bridge.vehicle()
    }

    /// The vehicle, mutable (to start the built-in mission).
    pub fn vehicle_mut(&mut self) -> &mut Vehicle {
        self.bridge.vehicle_mut()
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
        self.bridge.gcs()
    }

    /// Injects (or clears) faults from the next tick on.
    pub fn set_faults(&mut self, faults: Faults) {
        self.faults = faults;
    }

    /// Tells the vehicle how fast simulated time runs against the ground stations' wall clock
    /// (see [`vehicle::Vehicle::set_peer_clock_scale`]).
    pub fn set_peer_clock_scale(&mut self, sim_per_wall: f64) {
        self.bridge.vehicle_mut().set_peer_clock_scale(sim_per_wall);
    }

    /// One control period (1/30 s of simulated time). Cannot fail: see [`Bridge::step`].
    pub fn tick(&mut self) {
        self.tick += 1;
        // 1. The plant moves; the gondola reports over the byte pipe.
        self.gondola.step(self.dt);
        let now = self.gondola.now();
        while let Some((header, msg)) = self.gondola.poll_transmit() {
            if !self.faults.gondola_link_cut {
                self.pipe_to_bridge.push(&encode(header, &msg));
            }
        }
        while let Some(frame) = self.pipe_to_bridge.next_frame() {
            self.bridge.handle_gondola_frame(now, &frame);
        }
        // 2. Localization fix, then one bridge step (estimator, GCS traffic, control).
        let truth = *self.gondola.truth();
        let fix = if self.faults.camera_blackout {
            None
        } else {
            self.localizer.locate(&truth)
        };
        let out = self.bridge.step(
            now,
            LocalizationInput {
                fix,
                camera: CameraHealth::Ok,
                latency_ms: self.localizer.last_latency_ms(),
            },
        );
        self.events.append(&mut self.bridge.events);
        // 3. The motor command over the byte pipe.
        if !self.faults.gondola_link_cut {
            self.pipe_to_gondola.push(&out.command_frame);
        }
        while let Some(frame) = self.pipe_to_gondola.next_frame() {
            if let Ok((h, m)) = frame.decode() {
                self.gondola.handle_message(&h, &m);
            }
        }
        self.log.push(FlightSample {
            t_s: now.as_secs_f64(),
            truth_ned_m: truth.position_ned_m,
            truth_yaw_rad: truth.yaw_rad,
            estimate: out.pose,
            fix_xy_m: fix.map(|f| [f.x_m, f.y_m]),
            fix_yaw_rad: fix.map(|f| f.yaw_rad),
            armed: self.bridge.vehicle().autopilot().armed(),
            controls: out.controls,
        });
    }

    /// Serves the ground stations between control steps: reads every endpoint, runs protocol
    /// timeouts and sends the answers, at the current simulated time.
    pub fn service_gcs(&mut self) {
        self.bridge.service_gcs(self.gondola.now());
        self.events.append(&mut self.bridge.events);
    }

    /// Flushes the tlog.
    pub fn finish(&mut self) {
        self.bridge.finish();
    }
}

/// Paces a loop on simulated time. The loop is lock-step: each control step waits for its
/// camera fix (render + CNN), so a machine too slow for the asked speed slows the simulation
/// down instead of blinding the blimp; [`Pacer::achieved`] says how fast it really ran.
pub struct Pacer {
    speed: Speed,
    start_wall: Instant,
    start_sim: Duration,
    /// The achieved speed over the last second or so: (wall, sim) at the window's start, and
    /// the last full window's speed.
    window: std::cell::Cell<(Instant, Duration, Option<f64>)>,
}

impl Pacer {
    /// Starts pacing now at simulated time `sim_now`.
    pub fn new(speed: Speed, sim_now: Duration) -> Self {
        Self {
            speed,
            start_wall: Instant::now(),
            start_sim: sim_now,
            window: std::cell::Cell::new((Instant::now(), sim_now, None)),
        }
    }

    /// Simulated seconds per wall-clock second since the start (`None` before any time passed).
    pub fn achieved(&self, sim_now: Duration) -> Option<f64> {
        let wall = self.start_wall.elapsed().as_secs_f64();
        (wall > 0.0).then(|| sim_now.saturating_sub(self.start_sim).as_secs_f64() / wall)
    }

    /// Simulated seconds per wall-clock second over the last second of wall time (the asked
    /// speed until a second has passed; at `--speed max` what the machine gives).
    pub fn recent(&self, sim_now: Duration) -> f64 {
        let (t0, s0, last) = self.window.get();
        let wall = t0.elapsed().as_secs_f64();
        if wall >= 1.0 {
            let speed = sim_now.saturating_sub(s0).as_secs_f64() / wall;
            self.window.set((Instant::now(), sim_now, Some(speed)));
            return speed;
        }
        last.unwrap_or(match self.speed {
            Speed::Factor(f) => f,
            Speed::Max => 1.0,
        })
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
