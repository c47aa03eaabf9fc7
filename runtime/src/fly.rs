//! `blimp fly`: the bridge on real hardware. The gondola on a serial device or UDP, the camera
//! from V4L2 (or a replayed folder), the CNN on every frame on its own thread, the three PIDs at
//! 30 Hz on the wall clock, ground stations on the MAVLink endpoints. Nothing is simulated: the
//! same code flies a blimp or the `blimp gondola` emulator.
//!
//! Pre-flight checks, enforced when a ground station arms: the gondola must be talking, camera
//! frames must be arriving (within `camera_timeout_s`) at a size whose aspect ratio fits the
//! model's input, the CNN must be producing valid fixes and the laser must report a height. A
//! missing or unreadable model file, an unopenable gondola device or camera stop the bridge
//! before it starts, with the reason.
//!
//! With a motion-capture endpoint (`--truth`: ATT_POS_MOCAP or VISION_POSITION_ESTIMATE), every
//! published estimate is paired with the truth interpolated to its time, and the errors while
//! armed are reported like the paper's Table II.
//!
//! With a signing key (`--signing-key`, `[security]`), the gondola link is signed too: motor
//! commands go out signed and only gondola frames signed with the same key are used (the
//! gondola, or `blimp gondola`, needs the key).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use link::endpoint::{Endpoint, EndpointSpec};
use link::frame::RawFrame;
use serde::Serialize;
use vehicle::{CameraHealth, VehicleEvent};

use crate::bridge::{Bridge, BridgeOptions, LocalizationInput};
use crate::camera::{CameraSpec, GlitchStats, WorkerMsg};
use crate::cnn::{FrameFix, start_fix_worker};
use crate::flight_log::{Column, FlightLog, FlightSample, Keep, Stat, TableII};
use crate::localization::LocalizationFix;
use crate::mocap::{Pairing, TruthTrack};
use crate::sitl::CONTROL_RATE_HZ;

/// The link id of the bridge's signatures on the gondola link (0 on the GCS links).
const GONDOLA_LINK_ID: u8 = 1;

/// Everything `blimp fly` needs.
#[derive(Clone, Debug)]
pub struct FlyOptions {
    /// The bridge: configuration, GCS endpoints, tlog, state directory, plan, Zenoh mirror,
    /// raw or filtered localization.
    pub bridge: BridgeOptions,
    /// The gondola link, e.g. `serial:/dev/ttyUSB0:115200`.
    pub gondola: EndpointSpec,
    /// The camera source.
    pub camera: CameraSpec,
    /// Model file.
    pub model: PathBuf,
    /// Motion-capture endpoint for live error against the truth.
    pub truth: Option<EndpointSpec>,
    /// No camera frame for this long: "no camera frames", s.
    pub camera_timeout_s: f64,
    /// A truth pose further than this from an estimate's time leaves it unpaired, s.
    pub truth_tolerance_s: f64,
    /// Stop after this long, s (`None`: until Ctrl-C).
    pub duration_s: Option<f64>,
    /// Report folder.
    pub out_dir: PathBuf,
    /// Print status lines.
    pub progress: bool,
}

/// What `blimp fly` reports at the end.
#[derive(Clone, Debug, Serialize)]
pub struct FlyReport {
    /// The camera source.
    pub camera: String,
    /// The model file.
    pub model: String,
    /// Wall-clock run time, s.
    pub duration_s: f64,
    /// Camera frames received.
    pub frames: u64,
    /// Frames the CNN gave a valid fix for.
    pub fixes: u64,
    /// Frames whose network output was unusable.
    pub unusable_frames: u64,
    /// Frames not run through the CNN because their size does not fit the model.
    pub misfit_frames: u64,
    /// Fixes per second over the run.
    pub localization_rate_hz: f64,
    /// CNN time per frame, ms.
    pub inference_ms: Stat,
    /// Frame capture to pose used by the controller (and published), ms.
    pub latency_ms: Stat,
    /// Glitches detected in the camera stream.
    pub glitches: GlitchStats,
    /// Time armed, s.
    pub armed_s: f64,
    /// Estimates paired with a motion-capture pose.
    pub truth_paired: u64,
    /// Estimates without a motion-capture pose within the tolerance.
    pub truth_unpaired: u64,
    /// Errors against the motion capture while armed (only with `--truth`).
    pub table_ii: Option<TableII>,
    /// Why the camera stopped, if it did.
    pub camera_error: Option<String>,
}

/// A moment of the fly loop: both clocks it reads, passed in (the wall clock in flight, a
/// virtual one in tests).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Now {
    /// Time since the loop started: the schedule, the bridge, the gondola's liveness.
    pub since_start: Duration,
    /// The wall clock as time since the Unix epoch: camera frames and motion-capture poses are
    /// stamped in it, and signatures carry it.
    pub unix: Duration,
}

impl Now {
    /// The wall clock now, for a loop that started at `start`.
    pub fn wall(start: Instant) -> Self {
        Self {
            since_start: start.elapsed(),
            unix: link::signing::unix_now(),
        }
    }

    fn unix_s(self) -> f64 {
        self.unix.as_secs_f64()
    }
}

/// What the loop needs to know besides the bridge.
#[derive(Clone, Debug)]
pub struct LoopSettings {
    /// The model's input, (width, height) pixels: frames of another aspect ratio are refused.
    pub model_px: [u32; 2],
    /// No camera frame for this long: "no camera frames", s.
    pub camera_timeout_s: f64,
    /// A truth pose further than this from an estimate's time leaves it unpaired, s.
    pub truth_tolerance_s: f64,
    /// A motion-capture source feeds [`FlyLoop::on_truth`]: pair every estimate with it.
    pub with_truth: bool,
    /// Print status lines (and the vehicle's messages) on stdout.
    pub progress: bool,
    /// The camera source as written on the command line, for those lines.
    pub camera: String,
}

/// `blimp fly`'s loop as a scheduler without I/O: camera results, gondola frames, motion-capture
/// poses and the time come in as arguments; it says when the next control step is due and gives
/// the motor command to send. [`run`] drives it on the wall clock with real devices; a test
/// drives it on virtual time.
///
/// The schedule is frame-driven, as the paper's: a fix is flown on as soon as it exists; without
/// frames it still steps at 30 Hz; at most one step per half period, so a fast camera does not
/// make the controller run faster than 60 Hz.
pub struct FlyLoop {
    bridge: Bridge,
    settings: LoopSettings,
    gondola_signing: Option<link::signing::Session>,
    last_step: Duration,
    next_tick: Duration,
    newest: Option<FrameFix>,
    truth: TruthTrack,
    // Published estimates waiting for the truth around their time (Unix s).
    pending: std::collections::VecDeque<(f64, FlightSample)>,
    log: FlightLog,
    paired: u64,
    unpaired: u64,
    frames: u64,
    fixes: u64,
    unusable: u64,
    misfit: u64,
    inference_ms: Column,
    latency_ms: Column,
    last_latency_ms: Option<f64>,
    // When the newest frame arrived, its size and whether it fits.
    last_frame: Option<(Duration, [u32; 2], bool)>,
    glitches: GlitchStats,
    camera_error: Option<String>,
    camera_ended: bool,
    armed_ticks: u64,
    last_status: Duration,
}

impl FlyLoop {
    /// The loop around `bridge`; paired estimates go to `log`; with `gondola_signing`, motor
    /// commands go out signed and only gondola frames signed with the same key are used.
    pub fn new(
        bridge: Bridge,
        settings: LoopSettings,
        log: FlightLog,
        gondola_signing: Option<link::signing::Session>,
    ) -> Self {
        Self {
            bridge,
            settings,
            gondola_signing,
            last_step: Duration::ZERO,
            next_tick: Duration::ZERO,
            newest: None,
            truth: TruthTrack::default(),
            pending: Default::default(),
            log,
            paired: 0,
            unpaired: 0,
            frames: 0,
            fixes: 0,
            unusable: 0,
            misfit: 0,
            inference_ms: Column::default(),
            latency_ms: Column::default(),
            last_latency_ms: None,
            last_frame: None,
            glitches: GlitchStats::default(),
            camera_error: None,
            camera_ended: false,
            armed_ticks: 0,
            last_status: Duration::ZERO,
        }
    }

    /// The control period.
    fn period() -> Duration {
        Duration::from_secs_f64(1.0 / CONTROL_RATE_HZ)
    }

    /// Is a control step due at `now` (time since start)? The timer's tick is, and so is a
    /// new camera result once half a period has passed since the last step.
    pub fn step_due(&self, now: Duration) -> bool {
        now >= self.next_tick
            || (self.newest.is_some() && now >= self.last_step + Self::period() / 2)
    }

    /// The latest time the next step is due (time since start), if no frame comes first.
    pub fn next_tick(&self) -> Duration {
        self.next_tick
    }

    /// A message of the camera worker.
    pub fn on_camera(&mut self, now: Now, msg: WorkerMsg<FrameFix>) {
        match msg {
            WorkerMsg::Frame { item, glitches } => {
                self.frames += 1;
                self.inference_ms.push(item.inference.as_secs_f64() * 1e3);
                match (item.fits, item.fix) {
                    (false, _) => self.misfit += 1,
                    (true, None) => self.unusable += 1,
                    (true, Some(_)) => self.fixes += 1,
                }
                self.glitches = glitches;
                self.last_frame = Some((now.since_start, item.frame_px, item.fits));
                self.newest = Some(item);
            }
            WorkerMsg::Ended(err) => {
                if let Some(e) = &err {
                    tracing::error!("camera stopped: {e}");
                } else if self.settings.progress && !self.camera_ended {
                    println!("camera {}: no more frames", self.settings.camera);
                }
                self.camera_error = self.camera_error.take().or(err);
                self.camera_ended = true;
            }
        }
    }

    /// A message from the motion-capture endpoint, received at `now`.
    pub fn on_truth(&mut self, now: Now, msg: &mavlink::dialects::common::MavMessage) {
        self.truth.receive(msg, now.unix_s());
    }

    /// Serves the ground stations between steps.
    pub fn service_gcs(&mut self, now: Duration) {
        self.bridge.service_gcs(now);
    }

    /// Tells the ground stations (a STATUSTEXT), e.g. that the gondola link was reopened.
    pub fn announce(&mut self, severity: mavlink::dialects::common::MavSeverity, text: String) {
        self.bridge.vehicle_mut().announce(severity, text);
    }

    /// The bridge (vehicle state, gondola liveness).
    pub fn bridge(&self) -> &Bridge {
        &self.bridge
    }

    /// One control step at `now` with the gondola frames received since the last one; returns
    /// the motor command frame to send (signed when the gondola link is), `None` if it could not
    /// be signed (logged).
    pub fn step(&mut self, now: Now, gondola_frames: &[RawFrame]) -> Option<Vec<u8>> {
        self.last_step = now.since_start;
        for f in gondola_frames {
            if let Some(s) = &mut self.gondola_signing
                && let Err(why) = s.verify(f, now.unix)
            {
                tracing::debug!("gondola link: frame {} rejected: {why}", f.message_id);
                continue;
            }
            self.bridge.handle_gondola_frame(now.since_start, f);
        }
        let model_px = self.settings.model_px;
        let camera = match self.last_frame {
            Some((at, _, _))
                if (now.since_start.saturating_sub(at)).as_secs_f64()
                    > self.settings.camera_timeout_s =>
            {
                CameraHealth::NoFrames
            }
            None => CameraHealth::NoFrames,
            Some((_, frame_px, false)) => CameraHealth::WrongSize { frame_px, model_px },
            Some(_) => CameraHealth::Ok,
        };
        let newest = self.newest.take();
        // While frames flow, the timer is only a fallback, set later than the camera period so
        // that the next frame, not a timer step a hair before it, triggers the next step.
        let dt = Self::period();
        self.next_tick = now.since_start + if newest.is_some() { dt * 3 / 2 } else { dt };
        let fix = newest.as_ref().and_then(|r| r.fix);
        let latency = newest
            .as_ref()
            .filter(|r| r.fix.is_some())
            .map(|r| ((now.unix_s() - r.captured_unix_s) * 1e3).max(0.0));
        if let Some(ms) = latency {
            self.latency_ms.push(ms);
            self.last_latency_ms = Some(ms);
        }
        let out = self.bridge.step(
            now.since_start,
            LocalizationInput {
                fix,
                camera,
                latency_ms: latency.or(self.last_latency_ms),
            },
        );
        let armed = self.bridge.vehicle().autopilot().armed();
        self.armed_ticks += u64::from(armed);
        for ev in std::mem::take(&mut self.bridge.events) {
            if self.settings.progress
                && let VehicleEvent::Text(_, text) = ev
            {
                println!("{:7.1} s  {text}", now.since_start.as_secs_f64());
            }
        }
        if self.settings.with_truth {
            self.pair_with_truth(now, fix, &out, armed);
        }
        if self.settings.progress && now.since_start >= self.last_status + Duration::from_secs(5) {
            self.last_status = now.since_start;
            let g = self.bridge.gondola();
            println!(
                "{:7.1} s  {}  frames {} fixes {}  laser {}  gondola {}  {}",
                now.since_start.as_secs_f64(),
                camera,
                self.frames,
                self.fixes,
                g.laser_height_m(now.since_start)
                    .map_or("none".into(), |h| format!("{h:.2} m")),
                if g.online(now.since_start) {
                    "online"
                } else {
                    "silent"
                },
                if armed { "ARMED" } else { "disarmed" }
            );
        }
        match &mut self.gondola_signing {
            None => Some(out.command_frame),
            Some(s) => s
                .sign(&out.command_frame, now.unix)
                .inspect_err(|e| tracing::error!("gondola link: {e}"))
                .ok(),
        }
    }

    /// Live error against the motion capture: the published estimate waits for the truth
    /// around its time.
    fn pair_with_truth(
        &mut self,
        now: Now,
        fix: Option<LocalizationFix>,
        out: &crate::bridge::StepOutput,
        armed: bool,
    ) {
        let sample = FlightSample {
            t_s: now.since_start.as_secs_f64(),
            truth_ned_m: [0.0; 3],
            truth_yaw_rad: 0.0,
            estimate: out.pose,
            fix_xy_m: fix.map(|f| [f.x_m, f.y_m]),
            fix_yaw_rad: fix.map(|f| f.yaw_rad),
            armed,
            controls: out.controls,
        };
        let now_unix = now.unix_s();
        self.pending.push_back((now_unix, sample));
        while let Some((t, s)) = self.pending.front().copied() {
            match self
                .truth
                .pair(t, self.settings.truth_tolerance_s, now_unix)
            {
                Pairing::Pending => break,
                Pairing::NoTruth => self.unpaired += 1,
                Pairing::Paired(p) => {
                    self.paired += 1;
                    self.log.push(FlightSample {
                        truth_ned_m: p.position_ned_m,
                        truth_yaw_rad: p.yaw_rad,
                        ..s
                    });
                }
            }
            self.pending.pop_front();
        }
        self.truth.prune(now_unix - 10.0);
    }

    /// Ends the run at `now`: flushes the bridge and the truth log; the report (its `camera`
    /// and `model` fields are left empty for the caller).
    pub fn finish(mut self, now: Now) -> anyhow::Result<FlyReport> {
        self.bridge.finish();
        let duration_s = now.since_start.as_secs_f64();
        let report = FlyReport {
            camera: String::new(),
            model: String::new(),
            duration_s,
            frames: self.frames,
            fixes: self.fixes,
            unusable_frames: self.unusable,
            misfit_frames: self.misfit,
            localization_rate_hz: self.fixes as f64 / duration_s.max(1e-9),
            inference_ms: self.inference_ms.stat(),
            latency_ms: self.latency_ms.stat(),
            glitches: self.glitches,
            armed_s: self.armed_ticks as f64 / CONTROL_RATE_HZ,
            truth_paired: self.paired,
            truth_unpaired: self.unpaired,
            table_ii: self
                .settings
                .with_truth
                .then(|| crate::flight_log::table_ii(&self.log)),
            camera_error: self.camera_error,
        };
        self.log.finish()?;
        Ok(report)
    }
}

/// Runs the bridge until `stop` is set or the duration is over; writes the report.
pub fn run(opts: &FlyOptions, stop: &Arc<AtomicBool>) -> anyhow::Result<FlyReport> {
    if opts.camera == CameraSpec::Sim {
        anyhow::bail!(
            "camera sim renders from a simulated pose, which `blimp fly` does not have: use v4l2:/dev/videoN or dir:PATH (or `blimp serve` for a simulated blimp)"
        );
    }
    let net = crate::cnn::load_model(&opts.model)?;
    let model_px = crate::cnn::model_px(&net);
    let mut gondola = Endpoint::open(&opts.gondola)
        .with_context(|| format!("opening the gondola link {}", opts.gondola))?;
    let gondola_signing = opts
        .bridge
        .config
        .security
        .signing_key()?
        .map(|key| link::signing::Session::new(key, GONDOLA_LINK_ID, 0));
    let mut truth_link = match &opts.truth {
        Some(spec) => Some(
            Endpoint::open(spec)
                .with_context(|| format!("opening the motion-capture endpoint {spec}"))?,
        ),
        None => None,
    };
    let bridge = Bridge::new(&opts.bridge)?;
    let (camera, _) = crate::camera::open(&opts.camera, CONTROL_RATE_HZ)?;
    let mut worker = start_fix_worker(camera, net, 4)?;
    if opts.progress {
        println!(
            "flying: gondola {}, camera {}, model {} ({}x{}); Ctrl-C to stop",
            opts.gondola,
            opts.camera,
            opts.model.display(),
            model_px[0],
            model_px[1]
        );
    }
    // Paired estimates stream to fly-truth.csv; memory stays bounded however long it flies.
    let truth_csv = opts.out_dir.join("fly-truth.csv");
    let log = FlightLog::new(
        truth_link.is_some().then_some(truth_csv.as_path()),
        Keep::Report,
    )?;
    let settings = LoopSettings {
        model_px,
        camera_timeout_s: opts.camera_timeout_s,
        truth_tolerance_s: opts.truth_tolerance_s,
        with_truth: truth_link.is_some(),
        progress: opts.progress,
        camera: opts.camera.to_string(),
    };
    let mut fly = FlyLoop::new(bridge, settings, log, gondola_signing);

    let start = Instant::now();
    let deadline = opts.duration_s.map(|s| Duration::from_secs_f64(s.max(0.0)));
    let mut frames: Vec<RawFrame> = Vec::new();
    let mut truth_frames: Vec<RawFrame> = Vec::new();
    while !stop.load(Ordering::Relaxed) && deadline.is_none_or(|d| start.elapsed() < d) {
        // Between steps: serve the ground stations until the next step is due.
        loop {
            let now = Now::wall(start);
            if fly.step_due(now.since_start) {
                break;
            }
            if let Some(m) = worker.try_recv() {
                fly.on_camera(now, m);
                continue;
            }
            fly.service_gcs(now.since_start);
            std::thread::sleep(
                fly.next_tick()
                    .saturating_sub(start.elapsed())
                    .min(Duration::from_micros(200)),
            );
        }
        frames.clear();
        if let Err(e) = gondola.poll_recv(&mut frames) {
            tracing::warn!("gondola link: {e}");
        }
        // A serial gondola link that goes away is reopened by the endpoint; say so.
        while let Some(event) = gondola.poll_event() {
            let (severity, text) = link::router::link_event_text(gondola.spec(), &event);
            fly.announce(severity, text);
        }
        if let Some(link) = &mut truth_link {
            truth_frames.clear();
            if let Err(e) = link.poll_recv(&mut truth_frames) {
                tracing::warn!("motion-capture link: {e}");
            }
            let now = Now::wall(start);
            for f in &truth_frames {
                if let Ok((_, msg)) = f.decode() {
                    fly.on_truth(now, &msg);
                }
            }
        }
        while let Some(m) = worker.try_recv() {
            fly.on_camera(Now::wall(start), m);
        }
        if let Some(command) = fly.step(Now::wall(start), &frames)
            && let Err(e) = gondola.send(&command)
        {
            tracing::warn!("gondola link: {e}");
        }
    }
    // The worker may be blocked in a camera read; it ends with the next frame or at exit.
    let _ = worker.finish();
    let mut report = fly.finish(Now::wall(start))?;
    report.camera = opts.camera.to_string();
    report.model = opts.model.display().to_string();
    write_report(&report, &opts.out_dir)?;
    Ok(report)
}

impl FlyReport {
    /// The report as Markdown (what `report.md` holds and `blimp fly` prints at the end).
    pub fn markdown(&self) -> String {
        use std::fmt::Write as _;
        let mut s = String::new();
        let _ = writeln!(s, "# blimp fly\n");
        let _ = writeln!(
            s,
            "camera `{}`, model `{}`, {:.1} s, armed {:.1} s\n",
            self.camera, self.model, self.duration_s, self.armed_s
        );
        let _ = writeln!(
            s,
            "- frames {} (fixes {}, unusable {}, wrong size {}); localization {:.1} Hz",
            self.frames,
            self.fixes,
            self.unusable_frames,
            self.misfit_frames,
            self.localization_rate_hz
        );
        let _ = writeln!(
            s,
            "- CNN {:.1} ms median; frame capture to pose {:.1} ms median, {:.1} ms p99",
            self.inference_ms.median, self.latency_ms.median, self.latency_ms.p99
        );
        let g = self.glitches;
        let _ = writeln!(
            s,
            "- glitches: {} frozen, {} torn or rolled, {} colour bands, {} corrupt dropped",
            g.frozen, g.torn, g.banded, g.corrupt
        );
        if let Some(e) = &self.camera_error {
            let _ = writeln!(s, "- camera stopped: {e}");
        }
        if let Some(t) = &self.table_ii {
            let _ = writeln!(
                s,
                "\n## Against motion capture (Table II, while armed; {} estimates paired, {} not)\n",
                self.truth_paired, self.truth_unpaired
            );
            let _ = writeln!(s, "| error | mean | std |\n|---|---|---|");
            for (name, st, k) in [
                ("x (cm)", &t.x_m, 100.0),
                ("y (cm)", &t.y_m, 100.0),
                ("2D (cm)", &t.horizontal_m, 100.0),
                ("height (cm)", &t.height_m, 100.0),
                ("3D (cm)", &t.three_d_m, 100.0),
                ("heading (deg)", &t.heading_deg, 1.0),
            ] {
                let _ = writeln!(s, "| {name} | {:.1} | {:.1} |", st.mean * k, st.std * k);
            }
        }
        s
    }
}

fn write_report(report: &FlyReport, dir: &std::path::Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let md = dir.join("fly-report.md");
    std::fs::write(&md, report.markdown()).with_context(|| format!("writing {}", md.display()))?;
    let json = dir.join("fly-report.json");
    std::fs::write(&json, serde_json::to_string_pretty(report)?)
        .with_context(|| format!("writing {}", json.display()))?;
    Ok(())
}
