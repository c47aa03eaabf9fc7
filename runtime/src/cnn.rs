//! CNN localization: camera frame -> CNN -> (x, y, heading), off the control thread.
//!
//! One path for every camera: the camera worker ([`crate::camera::CameraWorker`]) pulls frames
//! from a source and runs [`fix_frame`] (the CNN) on each, off the control thread; `blimp fly`
//! reads its [`FrameFix`]es from a live or replayed camera ([`start_fix_worker`]), `blimp sim`
//! from the simulator's camera ([`Pipeline`]), which renders the room from the true pose through
//! the configured lens, with the wireless camera's noise, blur, exposure changes and glitches.
//! In lock-step simulation the fix of frame k is collected at frame k+1, one camera period
//! later, which is the pipeline's latency (33 ms at 30 Hz) plus nothing else: the loop waits
//! for it, so a seed still fixes the whole flight.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::Context;
use sim::render::{CameraModel, Effects, Pose, Room, SceneVariation};

use crate::camera::{Camera, CameraWorker, Frame, PoseRequests, SimCamera, WorkerMsg, unix_now_s};
use crate::localization::{LocalizationFix, Localizer};

/// Where the default model lives: committed in the repository (`models/`, next to this
/// crate's folder), produced by `blimp train`.
pub fn default_model_path() -> std::path::PathBuf {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    crate_dir
        .parent()
        .unwrap_or(crate_dir)
        .join("models")
        .join("compact.safetensors")
}

/// Loads a model file for CPU inference.
pub fn load_model(path: &Path) -> anyhow::Result<vision::LocNet> {
    load_model_on(path, &candle_core::Device::Cpu)
}

/// Loads a model file for inference on `device`.
pub fn load_model_on(path: &Path, device: &candle_core::Device) -> anyhow::Result<vision::LocNet> {
    vision::LocNet::load(path, device).with_context(|| format!("loading model {}", path.display()))
}

/// The network's fix for one camera image (resized to the model's input if need be); `None`
/// if the output is unusable: a (cos, sin) pair far from unit length means the network did not
/// recognise the image, and no fix is better than a wild one.
pub fn locate_in(net: &vision::LocNet, image: &sim::render::RgbImage) -> Option<LocalizationFix> {
    match net.predict_with_norm(std::slice::from_ref(image)) {
        Ok(out) => out.first().and_then(|(p, norm)| {
            (0.5..=1.5).contains(norm).then_some(LocalizationFix {
                x_m: f64::from(p.x_m),
                y_m: f64::from(p.y_m),
                yaw_rad: f64::from(p.yaw_rad),
            })
        }),
        Err(e) => {
            tracing::error!("CNN inference failed: {e}");
            None
        }
    }
}

/// Does a `frame` (width, height) fit a model for `model` (width, height)? The network resizes
/// its input, so any size with the same aspect ratio (within 2 %) does.
pub fn frame_fits(frame_px: [u32; 2], model_px: [u32; 2]) -> bool {
    let a = f64::from(frame_px[0]) * f64::from(model_px[1]);
    let b = f64::from(frame_px[1]) * f64::from(model_px[0]);
    frame_px.iter().all(|&v| v > 0) && (a - b).abs() <= 0.02 * b
}

/// One camera frame through the CNN: what the camera worker gives `blimp sim` and `blimp fly`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameFix {
    /// When the frame was captured (the frame's timestamp), Unix time, s.
    pub captured_unix_s: f64,
    /// When the fix was ready, Unix time, s.
    pub ready_unix_s: f64,
    /// The frame's (width, height), pixels.
    pub frame_px: [u32; 2],
    /// The frame's size fits the model (see [`frame_fits`]); a misfit frame is not run.
    pub fits: bool,
    /// The fix, `None` if the frame did not fit or the network's output was unusable (norm of
    /// (cos, sin) far from 1).
    pub fix: Option<LocalizationFix>,
    /// CNN time for this frame (wall clock).
    pub inference: Duration,
    /// The source put a glitch in this frame (known for the simulator's camera only).
    pub glitched: bool,
}

impl FrameFix {
    /// Frame captured -> fix ready.
    pub fn latency(&self) -> Duration {
        Duration::from_secs_f64((self.ready_unix_s - self.captured_unix_s).max(0.0))
    }
}

/// The one camera -> CNN -> fix step: runs `net` on `frame` if its size fits the model's input
/// (`model_px`, width x height); `ready_unix_s` reads the clock when the fix is ready (Unix
/// time, s; the wall clock in flight, a virtual one in tests).
pub fn fix_frame(
    net: &vision::LocNet,
    model_px: [u32; 2],
    frame: &Frame,
    ready_unix_s: impl FnOnce() -> f64,
) -> FrameFix {
    let frame_px = [frame.image.width(), frame.image.height()];
    let fits = frame_fits(frame_px, model_px);
    let t0 = Instant::now();
    let fix = if fits {
        locate_in(net, &frame.image)
    } else {
        None
    };
    let inference = t0.elapsed();
    FrameFix {
        captured_unix_s: frame.timestamp_s,
        ready_unix_s: ready_unix_s(),
        frame_px,
        fits,
        fix,
        inference,
        glitched: frame.known_glitch.is_some(),
    }
}

/// The model's input as (width, height), pixels.
pub fn model_px(net: &vision::LocNet) -> [u32; 2] {
    let [h, w] = net.input_hw();
    [w as u32, h as u32]
}

/// The camera worker running the CNN on every frame of `camera` (at most `capacity` results
/// waiting).
pub fn start_fix_worker(
    camera: Box<dyn Camera>,
    net: vision::LocNet,
    capacity: usize,
) -> anyhow::Result<CameraWorker<FrameFix>> {
    let px = model_px(&net);
    CameraWorker::start(
        camera,
        move |frame| fix_frame(&net, px, &frame, unix_now_s),
        None,
        capacity,
    )
}

/// The render + CNN pipeline of lock-step simulation: the simulator's camera renders each pose
/// it is given on the camera worker, which runs the CNN on it.
pub struct Pipeline {
    poses: Option<PoseRequests>,
    worker: Option<CameraWorker<FrameFix>>,
    in_flight: u64,
    /// Latency of every fix, for the report.
    pub latencies: Vec<Duration>,
    /// Glitched frames seen.
    pub glitched: u64,
    /// Outputs rejected as unusable.
    pub unusable: u64,
}

impl Pipeline {
    /// Starts the worker with `net` looking through `cam`.
    pub fn start(net: vision::LocNet, cam: SimCamera) -> anyhow::Result<Self> {
        let (camera, poses) = cam.lock_step();
        let worker = start_fix_worker(Box::new(camera), net, 4)?;
        Ok(Self {
            poses: Some(poses),
            worker: Some(worker),
            in_flight: 0,
            latencies: Vec::new(),
            glitched: 0,
            unusable: 0,
        })
    }

    /// Submits the frame seen from `truth`; returns the previous frame's result, waiting for it
    /// (lock-step simulation).
    pub fn exchange(&mut self, truth: &sim::BlimpState) -> Option<FrameFix> {
        let mut result = None;
        if self.in_flight > 0
            && let Some(w) = &mut self.worker
            && let Some(WorkerMsg::Frame { item, .. }) = w.recv()
        {
            self.in_flight -= 1;
            result = Some(item);
        }
        self.submit(truth);
        result.inspect(|r| self.record(r))
    }

    fn record(&mut self, r: &FrameFix) {
        self.latencies.push(r.latency());
        if r.glitched {
            self.glitched += 1;
        }
        if r.fix.is_none() {
            self.unusable += 1;
        }
    }

    fn submit(&mut self, truth: &sim::BlimpState) {
        let pose = Pose {
            position_ned_m: truth.position_ned_m,
            yaw_rad: truth.yaw_rad,
            roll_rad: truth.roll_rad,
            pitch_rad: truth.pitch_rad,
        };
        if let Some(poses) = &self.poses
            && poses.send(unix_now_s(), pose)
        {
            self.in_flight += 1;
        }
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        // No more poses: the camera ends, and with it the worker.
        self.poses = None;
        if let Some(w) = self.worker.take() {
            let _ = w.finish();
        }
    }
}

/// The CNN as a [`Localizer`] in lock-step simulation.
pub struct CnnLocalizer {
    /// The pipeline (latency and glitch statistics).
    pub pipeline: Pipeline,
}

impl Localizer for CnnLocalizer {
    fn name(&self) -> &'static str {
        "cnn"
    }

    fn locate(&mut self, truth: &sim::BlimpState) -> Option<LocalizationFix> {
        self.pipeline.exchange(truth).and_then(|r| r.fix)
    }

    fn last_latency_ms(&self) -> Option<f64> {
        self.pipeline
            .latencies
            .last()
            .map(|d| d.as_secs_f64() * 1000.0)
    }

    fn stats(&self) -> crate::localization::LocalizerStats {
        let p = &self.pipeline;
        let mut ms: Vec<f64> = p
            .latencies
            .iter()
            .map(|d| d.as_secs_f64() * 1000.0)
            .collect();
        ms.sort_by(|a, b| a.total_cmp(b));
        let pick =
            |q: f64| (!ms.is_empty()).then(|| ms[((ms.len() - 1) as f64 * q).round() as usize]);
        crate::localization::LocalizerStats {
            frames: ms.len() as u64,
            latency_median_ms: pick(0.5),
            latency_p99_ms: pick(0.99),
            glitched_frames: p.glitched,
            unusable_frames: p.unusable,
        }
    }
}

impl CnnLocalizer {
    /// The CNN looking through the simulated wireless camera at `room`, with a scene
    /// variation and frame effects drawn from `seed` (a session the network has not seen).
    pub fn simulated(model: &Path, room: Room, seed: u64) -> anyhow::Result<Self> {
        let net = load_model(model)?;
        let [h, w] = net.input_hw();
        let scene = SceneVariation::sample(&room, seed ^ 0x5e55_1011);
        let camera = CameraModel::with_size(w as u32, h as u32);
        let effects = Effects::wireless();
        Ok(Self {
            pipeline: Pipeline::start(
                net,
                SimCamera::new(room, scene, camera, effects, seed, 0.0),
            )?,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::frame_fits;

    #[test]
    fn frames_fit_a_model_of_the_same_aspect_ratio() {
        assert!(frame_fits([128, 128], [128, 128]));
        assert!(frame_fits([480, 480], [128, 128]));
        assert!(frame_fits([640, 480], [224, 168]));
        assert!(!frame_fits([640, 480], [128, 128]));
        assert!(!frame_fits([0, 0], [128, 128]));
    }
}
