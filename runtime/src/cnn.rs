//! CNN localization: camera frame -> CNN -> (x, y, heading), off the control thread.
//!
//! In simulation the camera is the renderer (`sim::render`) looking from the true pose through
//! the configured lens, with the wireless camera's noise, blur, exposure changes and glitches;
//! a worker thread renders and runs the network while the control loop goes on. The fix of
//! frame k is collected at frame k+1, one camera period later, which is the pipeline's latency
//! (33 ms at 30 Hz) plus nothing else: in lock-step simulation the loop waits for it, so a seed
//! still fixes the whole flight; in real time ([`Pipeline::try_latest`]) it never waits.

use std::path::Path;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use sim::render::{CameraModel, Effects, Pose, Room, SceneVariation, render_frame};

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

/// One result of the pipeline.
#[derive(Clone, Copy, Debug)]
pub struct PipelineFix {
    /// Frame number.
    pub frame: u64,
    /// The fix, `None` if the network's output was unusable (norm of (cos, sin) far from 1).
    pub fix: Option<LocalizationFix>,
    /// Frame submitted -> fix ready, wall clock.
    pub latency: Duration,
    /// The frame was glitched (known in simulation only).
    pub glitched: bool,
}

struct Job {
    frame: u64,
    pose: Pose,
    previous: Option<Pose>,
    submitted: Instant,
}

/// The render + CNN worker.
pub struct Pipeline {
    jobs: Option<SyncSender<Job>>,
    results: Receiver<PipelineFix>,
    worker: Option<JoinHandle<()>>,
    frame: u64,
    in_flight: u64,
    previous: Option<Pose>,
    /// Latency of every fix, for the report.
    pub latencies: Vec<Duration>,
    /// Glitched frames seen.
    pub glitched: u64,
    /// Outputs rejected as unusable.
    pub unusable: u64,
}

/// What the simulated camera sees and how.
#[derive(Clone, Debug)]
pub struct SimCamera {
    /// The room.
    pub room: Room,
    /// This session's scene variation.
    pub scene: SceneVariation,
    /// Lens and mounting (its size must match the model's input, or the model resizes).
    pub camera: CameraModel,
    /// Noise, blur, exposure, glitches.
    pub effects: Effects,
    /// Seed of the frame effects.
    pub seed: u64,
}

impl Pipeline {
    /// Starts the worker with `net` looking through `cam`.
    pub fn start(net: vision::LocNet, cam: SimCamera) -> Self {
        let (job_tx, job_rx) = sync_channel::<Job>(2);
        let (res_tx, res_rx) = sync_channel::<PipelineFix>(4);
        let worker = std::thread::spawn(move || {
            while let Ok(job) = job_rx.recv() {
                let seed = cam.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ job.frame;
                let frame = render_frame(
                    &cam.room,
                    &cam.scene,
                    &job.pose,
                    &cam.camera,
                    &cam.effects,
                    seed,
                    job.previous.as_ref(),
                );
                let fix = locate_in(&net, &frame.image);
                let out = PipelineFix {
                    frame: job.frame,
                    fix,
                    latency: job.submitted.elapsed(),
                    glitched: frame.glitch.is_some(),
                };
                if res_tx.send(out).is_err() {
                    return;
                }
            }
        });
        Self {
            jobs: Some(job_tx),
            results: res_rx,
            worker: Some(worker),
            frame: 0,
            in_flight: 0,
            previous: None,
            latencies: Vec::new(),
            glitched: 0,
            unusable: 0,
        }
    }

    /// Submits the frame seen from `truth`; returns the previous frame's result, waiting for it
    /// (lock-step simulation).
    pub fn exchange(&mut self, truth: &sim::BlimpState) -> Option<PipelineFix> {
        let result = if self.in_flight > 0 {
            self.results.recv().ok()
        } else {
            None
        };
        if result.is_some() {
            self.in_flight -= 1;
        }
        self.submit(truth);
        result.inspect(|r| self.record(r))
    }

    /// Submits a frame if the worker has room, and returns the newest finished result without
    /// waiting (real time).
    pub fn try_latest(&mut self, truth: &sim::BlimpState) -> Option<PipelineFix> {
        let mut latest = None;
        while let Ok(r) = self.results.try_recv() {
            self.in_flight -= 1;
            self.record(&r);
            latest = Some(r);
        }
        if self.in_flight < 2 {
            self.submit(truth);
        }
        latest
    }

    fn record(&mut self, r: &PipelineFix) {
        self.latencies.push(r.latency);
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
        let job = Job {
            frame: self.frame,
            pose,
            previous: self.previous,
            submitted: Instant::now(),
        };
        self.previous = Some(pose);
        self.frame += 1;
        if let Some(tx) = &self.jobs
            && tx.send(job).is_ok()
        {
            self.in_flight += 1;
        }
    }
}

impl Drop for Pipeline {
    fn drop(&mut self) {
        self.jobs = None;
        while self.results.try_recv().is_ok() {}
        if let Some(w) = self.worker.take() {
            // The worker ends when the job channel closes; drain so it is not stuck sending.
            while !w.is_finished() {
                while self.results.try_recv().is_ok() {}
                std::thread::sleep(Duration::from_millis(1));
            }
            let _ = w.join();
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
                SimCamera {
                    room,
                    scene,
                    camera,
                    effects,
                    seed,
                },
            ),
        })
    }
}
