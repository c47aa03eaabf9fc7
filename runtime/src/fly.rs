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
use std::sync::mpsc::{Receiver, sync_channel};
use std::time::{Duration, Instant};

use anyhow::Context;
use link::endpoint::{Endpoint, EndpointSpec};
use link::frame::RawFrame;
use serde::Serialize;
use vehicle::{CameraHealth, VehicleEvent};

use crate::bridge::{Bridge, BridgeOptions, LocalizationInput};
use crate::camera::{CameraSpec, GlitchStats, unix_now_s};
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

/// One camera frame through the CNN.
struct FrameResult {
    captured_unix_s: f64,
    fix: Option<LocalizationFix>,
    frame_px: [u32; 2],
    fits: bool,
    inference: Duration,
    glitches: GlitchStats,
}

enum CameraMsg {
    Frame(FrameResult),
    Ended(Option<String>),
}

/// Does a `frame` (width, height) fit a model for `model` (width, height)? The network resizes
/// its input, so any size with the same aspect ratio (within 2 %) does.
pub fn frame_fits(frame_px: [u32; 2], model_px: [u32; 2]) -> bool {
    let a = f64::from(frame_px[0]) * f64::from(model_px[1]);
    let b = f64::from(frame_px[1]) * f64::from(model_px[0]);
    frame_px.iter().all(|&v| v > 0) && (a - b).abs() <= 0.02 * b
}

/// The camera + CNN worker: reads frames as they come and sends one result per frame (a
/// bounded channel: if the control loop is late, the worker waits rather than piling up).
fn start_camera(
    spec: &CameraSpec,
    net: vision::LocNet,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<(Receiver<CameraMsg>, std::thread::JoinHandle<()>)> {
    let (mut camera, _) = crate::camera::open(spec, CONTROL_RATE_HZ)?;
    let [mh, mw] = net.input_hw();
    let model_px = [mw as u32, mh as u32];
    let (tx, rx) = sync_channel(4);
    let worker = std::thread::Builder::new()
        .name("camera".into())
        .spawn(move || {
            let ended = loop {
                if stop.load(Ordering::Relaxed) {
                    break None;
                }
                let frame = match camera.next_frame() {
                    Ok(Some(f)) => f,
                    Ok(None) => break None,
                    Err(e) => break Some(format!("{e:#}")),
                };
                let frame_px = [frame.image.width(), frame.image.height()];
                let fits = frame_fits(frame_px, model_px);
                let t0 = Instant::now();
                let fix = if fits {
                    crate::cnn::locate_in(&net, &frame.image)
                } else {
                    None
                };
                let msg = CameraMsg::Frame(FrameResult {
                    captured_unix_s: frame.timestamp_s,
                    fix,
                    frame_px,
                    fits,
                    inference: t0.elapsed(),
                    glitches: camera.glitch_stats(),
                });
                if tx.send(msg).is_err() {
                    return;
                }
            };
            let _ = tx.send(CameraMsg::Ended(ended));
        })
        .context("starting the camera thread")?;
    Ok((rx, worker))
}

/// Runs the bridge until `stop` is set or the duration is over; writes the report.
pub fn run(opts: &FlyOptions, stop: &Arc<AtomicBool>) -> anyhow::Result<FlyReport> {
    if opts.camera == CameraSpec::Sim {
        anyhow::bail!(
            "camera sim renders from a simulated pose, which `blimp fly` does not have: use v4l2:/dev/videoN or dir:PATH (or `blimp sim --serve` for a simulated blimp)"
        );
    }
    let net = crate::cnn::load_model(&opts.model)?;
    let [mh, mw] = net.input_hw();
    let model_px = [mw as u32, mh as u32];
    let mut gondola = Endpoint::open(&opts.gondola)
        .with_context(|| format!("opening the gondola link {}", opts.gondola))?;
    let mut gondola_signing = opts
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
    let mut bridge = Bridge::new(&opts.bridge)?;
    let camera_stop = Arc::new(AtomicBool::new(false));
    let (camera_rx, camera_worker) = start_camera(&opts.camera, net, camera_stop.clone())?;
    if opts.progress {
        println!(
            "flying: gondola {}, camera {}, model {} ({}x{}); Ctrl-C to stop",
            opts.gondola,
            opts.camera,
            opts.model.display(),
            mw,
            mh
        );
    }

    let dt = Duration::from_secs_f64(1.0 / CONTROL_RATE_HZ);
    let start = Instant::now();
    let mut next_tick = start;
    let mut last_step = start;
    let mut frames: Vec<RawFrame> = Vec::new();
    let mut truth = TruthTrack::default();
    // Published estimates waiting for the truth around their time.
    let mut pending: std::collections::VecDeque<(f64, FlightSample)> = Default::default();
    // Paired estimates stream to fly-truth.csv; memory stays bounded however long it flies.
    let truth_csv = opts.out_dir.join("fly-truth.csv");
    let mut log = FlightLog::new(
        truth_link.is_some().then_some(truth_csv.as_path()),
        Keep::Report,
    )?;
    let (mut paired, mut unpaired) = (0u64, 0u64);
    let (mut n_frames, mut n_fixes, mut n_unusable, mut n_misfit) = (0u64, 0u64, 0u64, 0u64);
    let mut inference_ms = Column::default();
    let mut latency_ms = Column::default();
    let mut last_latency_ms = None;
    let mut last_frame: Option<(Instant, [u32; 2], bool)> = None;
    let mut glitches = GlitchStats::default();
    let mut camera_error = None;
    let mut camera_ended = false;
    let mut armed_ticks = 0u64;
    let mut last_status = Instant::now();
    let deadline = opts
        .duration_s
        .map(|s| start + Duration::from_secs_f64(s.max(0.0)));

    while !stop.load(Ordering::Relaxed) && deadline.is_none_or(|d| Instant::now() < d) {
        // Between steps: serve the ground stations until the next step is due or a camera
        // result arrives (the loop is frame-driven, as the paper's: a fix is flown on as soon
        // as it exists; without frames it still steps at 30 Hz). At most one step per half
        // period, so a fast camera does not make the controller run faster than 60 Hz.
        let mut inbox = Vec::new();
        let earliest = last_step + dt / 2;
        while Instant::now() < next_tick {
            if let Ok(m) = camera_rx.try_recv() {
                let frame = matches!(m, CameraMsg::Frame(_));
                inbox.push(m);
                if frame && Instant::now() >= earliest {
                    break;
                }
            }
            bridge.service_gcs(start.elapsed());
            std::thread::sleep(
                next_tick
                    .saturating_duration_since(Instant::now())
                    .min(Duration::from_micros(200)),
            );
        }
        last_step = Instant::now();
        let now = start.elapsed();
        frames.clear();
        if let Err(e) = gondola.poll_recv(&mut frames) {
            tracing::warn!("gondola link: {e}");
        }
        // A serial gondola link that goes away is reopened by the endpoint; say so.
        while let Some(event) = gondola.poll_event() {
            let (severity, text) = link::router::link_event_text(gondola.spec(), &event);
            bridge.vehicle_mut().announce(severity, text);
        }
        for f in &frames {
            if let Some(s) = &mut gondola_signing
                && let Err(why) = s.verify(f, link::signing::unix_now())
            {
                tracing::debug!("gondola link: frame {} rejected: {why}", f.message_id);
                continue;
            }
            bridge.handle_gondola_frame(now, f);
        }
        if let Some(link) = &mut truth_link {
            frames.clear();
            if let Err(e) = link.poll_recv(&mut frames) {
                tracing::warn!("motion-capture link: {e}");
            }
            let t = unix_now_s();
            for f in &frames {
                if let Ok((_, msg)) = f.decode() {
                    truth.receive(&msg, t);
                }
            }
        }
        // The newest camera result.
        let mut newest: Option<FrameResult> = None;
        let mut inbox = inbox.into_iter();
        loop {
            match inbox.next().ok_or(()).or_else(|()| camera_rx.try_recv()) {
                Ok(CameraMsg::Frame(r)) => {
                    n_frames += 1;
                    inference_ms.push(r.inference.as_secs_f64() * 1e3);
                    match (r.fits, r.fix) {
                        (false, _) => n_misfit += 1,
                        (true, None) => n_unusable += 1,
                        (true, Some(_)) => n_fixes += 1,
                    }
                    glitches = r.glitches;
                    last_frame = Some((Instant::now(), r.frame_px, r.fits));
                    newest = Some(r);
                }
                Ok(CameraMsg::Ended(err)) => {
                    if let Some(e) = &err {
                        tracing::error!("camera stopped: {e}");
                    } else if opts.progress && !camera_ended {
                        println!("camera {}: no more frames", opts.camera);
                    }
                    camera_error = camera_error.or(err);
                    camera_ended = true;
                }
                Err(_) => break,
            }
        }
        let camera = match last_frame {
            Some((at, _, _)) if at.elapsed().as_secs_f64() > opts.camera_timeout_s => {
                CameraHealth::NoFrames
            }
            None => CameraHealth::NoFrames,
            Some((_, frame_px, false)) => CameraHealth::WrongSize { frame_px, model_px },
            Some(_) => CameraHealth::Ok,
        };
        // While frames flow, the timer is only a fallback, set later than the camera period so
        // that the next frame, not a timer step a hair before it, triggers the next step.
        next_tick = last_step + if newest.is_some() { dt * 3 / 2 } else { dt };
        let fix = newest.as_ref().and_then(|r| r.fix);
        let latency = newest
            .as_ref()
            .filter(|r| r.fix.is_some())
            .map(|r| ((unix_now_s() - r.captured_unix_s) * 1e3).max(0.0));
        if let Some(ms) = latency {
            latency_ms.push(ms);
            last_latency_ms = Some(ms);
        }
        let out = bridge.step(
            now,
            LocalizationInput {
                fix,
                camera,
                latency_ms: latency.or(last_latency_ms),
            },
        );
        let command = match &mut gondola_signing {
            None => Ok(out.command_frame),
            Some(s) => s.sign(&out.command_frame, link::signing::unix_now()),
        };
        match command.map(|c| gondola.send(&c)) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => tracing::warn!("gondola link: {e}"),
            Err(e) => tracing::error!("gondola link: {e}"),
        }
        let armed = bridge.vehicle().autopilot().armed();
        armed_ticks += u64::from(armed);
        for ev in std::mem::take(&mut bridge.events) {
            if opts.progress
                && let VehicleEvent::Text(_, text) = ev
            {
                println!("{:7.1} s  {text}", now.as_secs_f64());
            }
        }
        // Live error against the motion capture.
        if truth_link.is_some() {
            let sample = FlightSample {
                t_s: now.as_secs_f64(),
                truth_ned_m: [0.0; 3],
                truth_yaw_rad: 0.0,
                estimate: out.pose,
                fix_xy_m: fix.map(|f| [f.x_m, f.y_m]),
                fix_yaw_rad: fix.map(|f| f.yaw_rad),
                armed,
                controls: out.controls,
            };
            pending.push_back((unix_now_s(), sample));
            let now_unix = unix_now_s();
            while let Some((t, s)) = pending.front().copied() {
                match truth.pair(t, opts.truth_tolerance_s, now_unix) {
                    Pairing::Pending => break,
                    Pairing::NoTruth => unpaired += 1,
                    Pairing::Paired(p) => {
                        paired += 1;
                        log.push(FlightSample {
                            truth_ned_m: p.position_ned_m,
                            truth_yaw_rad: p.yaw_rad,
                            ..s
                        });
                    }
                }
                pending.pop_front();
            }
            truth.prune(now_unix - 10.0);
        }
        if opts.progress && last_status.elapsed() >= Duration::from_secs(5) {
            last_status = Instant::now();
            let g = bridge.gondola();
            println!(
                "{:7.1} s  {}  frames {n_frames} fixes {n_fixes}  laser {}  gondola {}  {}",
                now.as_secs_f64(),
                camera,
                g.laser_height_m(now)
                    .map_or("none".into(), |h| format!("{h:.2} m")),
                if g.online(now) { "online" } else { "silent" },
                if armed { "ARMED" } else { "disarmed" }
            );
        }
    }
    camera_stop.store(true, Ordering::Relaxed);
    bridge.finish();
    drop(camera_rx);
    // The worker may be blocked in a camera read; it ends with the next frame or at exit.
    if camera_worker.is_finished() {
        let _ = camera_worker.join();
    }
    let duration_s = start.elapsed().as_secs_f64();
    let report = FlyReport {
        camera: opts.camera.to_string(),
        model: opts.model.display().to_string(),
        duration_s,
        frames: n_frames,
        fixes: n_fixes,
        unusable_frames: n_unusable,
        misfit_frames: n_misfit,
        localization_rate_hz: n_fixes as f64 / duration_s.max(1e-9),
        inference_ms: inference_ms.stat(),
        latency_ms: latency_ms.stat(),
        glitches,
        armed_s: armed_ticks as f64 / CONTROL_RATE_HZ,
        truth_paired: paired,
        truth_unpaired: unpaired,
        table_ii: (truth_link.is_some()).then(|| crate::flight_log::table_ii(&log)),
        camera_error,
    };
    log.finish()?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_fit_a_model_of_the_same_aspect_ratio() {
        assert!(frame_fits([128, 128], [128, 128]));
        assert!(frame_fits([480, 480], [128, 128]));
        assert!(frame_fits([640, 480], [224, 168]));
        assert!(!frame_fits([640, 480], [128, 128]));
        assert!(!frame_fits([0, 0], [128, 128]));
    }
}
