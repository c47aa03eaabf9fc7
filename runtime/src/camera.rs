//! Camera sources: the simulator's renderer, an image folder or dataset replay, and a live V4L2
//! device (Linux; [`V4l2Camera`]); plus glitch detection statistics for any source.
//!
//! On the command line a source is written `sim`, `dir:PATH` or `v4l2:/dev/videoN`
//! ([`CameraSpec`]).
//!
//! Timestamps: a source stamps each frame with the time it was captured, in seconds. Live and
//! real-time replayed sources use Unix time on this host (so frames pair with motion-capture
//! poses received here); a replay at full speed keeps the timestamps of its `poses.csv`.

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

#[cfg(target_os = "linux")]
mod v4l2;
mod worker;
#[cfg(target_os = "linux")]
pub use v4l2::{V4l2Camera, packed_rgb, yuyv_to_rgb};
pub use worker::{CameraWorker, WorkerMsg};

use anyhow::Context;
use sim::render::{
    CameraModel, Effects, Glitch, Pose, RgbImage, Room, SceneVariation, render_frame,
};

/// Where frames come from, as written on the command line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CameraSpec {
    /// The simulator's renderer (`sim`).
    Sim,
    /// An image folder or a dataset split folder (`dir:PATH`).
    Dir(PathBuf),
    /// A V4L2 device (`v4l2:/dev/videoN`).
    V4l2(PathBuf),
}

impl FromStr for CameraSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "sim" {
            return Ok(CameraSpec::Sim);
        }
        match s.split_once(':') {
            Some(("dir", p)) if !p.is_empty() => Ok(CameraSpec::Dir(p.into())),
            Some(("v4l2", p)) if !p.is_empty() => Ok(CameraSpec::V4l2(p.into())),
            _ => Err(format!(
                "camera source `{s}`: expected sim, dir:PATH or v4l2:/dev/videoN"
            )),
        }
    }
}

impl std::fmt::Display for CameraSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CameraSpec::Sim => write!(f, "sim"),
            CameraSpec::Dir(p) => write!(f, "dir:{}", p.display()),
            CameraSpec::V4l2(p) => write!(f, "v4l2:{}", p.display()),
        }
    }
}

/// One captured frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Capture time, s (see the [module docs](self)).
    pub timestamp_s: f64,
    /// The image.
    pub image: RgbImage,
    /// The glitch the source itself put in the frame: known for the simulator's camera only
    /// (live and replayed sources: `None`; what is detected in any stream is in
    /// [`GlitchStats`]).
    pub known_glitch: Option<Glitch>,
}

/// Counts of frames and of the glitches seen in them (also the `glitches` object of `blimp
/// fly`'s report.json).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct GlitchStats {
    /// Frames delivered.
    pub frames: u64,
    /// Frames identical (or nearly) to the one before.
    pub frozen: u64,
    /// Frames with a horizontal discontinuity (tearing, a rolled frame).
    pub torn: u64,
    /// Frames with saturated colour bands.
    pub banded: u64,
    /// Frames dropped before delivery: undecodable (a corrupt MJPEG) or flagged erroneous by
    /// the driver (live devices only).
    pub corrupt: u64,
}

impl GlitchStats {
    /// Frames with any detected glitch.
    pub fn glitched(&self) -> u64 {
        self.frozen + self.torn + self.banded
    }

    /// Fraction of frames glitched.
    pub fn rate(&self) -> f64 {
        if self.frames == 0 {
            0.0
        } else {
            self.glitched() as f64 / self.frames as f64
        }
    }
}

impl std::fmt::Display for GlitchStats {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} frames, {} glitched ({:.1}%): {} frozen, {} torn or rolled, {} colour bands",
            self.frames,
            self.glitched(),
            100.0 * self.rate(),
            self.frozen,
            self.torn,
            self.banded
        )?;
        if self.corrupt > 0 {
            write!(f, "; {} corrupt frames dropped", self.corrupt)?;
        }
        Ok(())
    }
}

/// What [`GlitchDetector`] saw in a frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DetectedGlitch {
    /// Same as the previous frame.
    Frozen,
    /// A row where the picture jumps (tear, roll).
    Torn,
    /// Rows of saturated colour.
    Banded,
}

/// Detects the wireless-camera glitches of the paper's Fig. 4 in a stream of frames, from image
/// statistics alone: a frozen frame repeats the previous one; a tear or roll makes one row differ
/// from the row above far more than rows usually do; a colour band is a run of rows much more
/// saturated than the rest ([`vision::glitch::find`]). Heuristics: tuned on the renderer's
/// glitches, they miss mild ones.
#[derive(Clone, Debug, Default)]
pub struct GlitchDetector {
    previous: Option<RgbImage>,
    stats: GlitchStats,
}

impl GlitchDetector {
    /// Looks at the next frame; counts and returns what it found.
    pub fn observe(&mut self, img: &RgbImage) -> Option<DetectedGlitch> {
        self.stats.frames += 1;
        let found = classify(img, self.previous.as_ref());
        match found {
            Some(DetectedGlitch::Frozen) => self.stats.frozen += 1,
            Some(DetectedGlitch::Torn) => self.stats.torn += 1,
            Some(DetectedGlitch::Banded) => self.stats.banded += 1,
            None => {}
        }
        self.previous = Some(img.clone());
        found
    }

    /// Counts so far.
    pub fn stats(&self) -> GlitchStats {
        self.stats
    }
}

fn classify(img: &RgbImage, previous: Option<&RgbImage>) -> Option<DetectedGlitch> {
    if img.width() < 4 || img.height() < 8 {
        return None;
    }
    if let Some(prev) = previous.filter(|p| p.dimensions() == img.dimensions())
        && vision::glitch::mean_abs_difference(img, prev) < 0.25
    {
        return Some(DetectedGlitch::Frozen);
    }
    match vision::glitch::find(img)? {
        vision::glitch::FrameGlitch::Torn => Some(DetectedGlitch::Torn),
        vision::glitch::FrameGlitch::Banded => Some(DetectedGlitch::Banded),
    }
}

/// A frame source.
pub trait Camera: Send {
    /// The next frame, waiting for it if need be; `None` when the source has ended.
    fn next_frame(&mut self) -> anyhow::Result<Option<Frame>>;
    /// Glitches detected so far.
    fn glitch_stats(&self) -> GlitchStats;
    /// The source as written on the command line.
    fn describe(&self) -> String;
}

/// Opens a source. `sim` renders the default room from the pose set through the returned
/// [`PoseHandle`] (at `rate_hz`); `dir:` replays in real time at the recorded intervals (or
/// `rate_hz` for a plain image folder).
pub fn open(
    spec: &CameraSpec,
    rate_hz: f64,
) -> anyhow::Result<(Box<dyn Camera>, Option<PoseHandle>)> {
    match spec {
        CameraSpec::Sim => {
            let cam = SimCamera::new(
                Room::default(),
                SceneVariation::default(),
                CameraModel::default(),
                Effects::wireless(),
                1,
                rate_hz,
            );
            let handle = cam.pose_handle();
            Ok((Box::new(cam), Some(handle)))
        }
        CameraSpec::Dir(path) => Ok((Box::new(DirCamera::open(path, rate_hz, true)?), None)),
        #[cfg(target_os = "linux")]
        CameraSpec::V4l2(path) => Ok((Box::new(V4l2Camera::open(path, None)?), None)),
        #[cfg(not(target_os = "linux"))]
        CameraSpec::V4l2(path) => anyhow::bail!(
            "camera v4l2:{}: V4L2 capture exists on Linux only",
            path.display()
        ),
    }
}

/// Unix time now, s.
pub fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// The pose a [`SimCamera`] renders from, shared with whoever moves the blimp.
pub type PoseHandle = Arc<Mutex<Pose>>;

/// The simulator's camera: renders the room from the current pose with the wireless camera's
/// effects and glitches ([`sim::render::render_frame`]; a frozen frame shows the previous
/// frame's pose). Frame `k` of a camera with seed `s` is a pure function of `s`, `k`, its pose
/// and the previous frame's pose, so a seed fixes every image of a lock-step flight.
pub struct SimCamera {
    room: Room,
    scene: SceneVariation,
    camera: CameraModel,
    effects: Effects,
    seed: u64,
    pose: PoseHandle,
    index: u64,
    previous: Option<Pose>,
    period: Duration,
    start: Option<Instant>,
    detector: GlitchDetector,
}

impl SimCamera {
    /// A camera at `rate_hz` (0: as fast as frames are asked for).
    pub fn new(
        room: Room,
        scene: SceneVariation,
        camera: CameraModel,
        effects: Effects,
        seed: u64,
        rate_hz: f64,
    ) -> Self {
        let period = if rate_hz > 0.0 {
            Duration::from_secs_f64(1.0 / rate_hz)
        } else {
            Duration::ZERO
        };
        Self {
            room,
            scene,
            camera,
            effects,
            seed,
            pose: Arc::new(Mutex::new(Pose::level(0.0, 0.0, 1.0, 0.0))),
            index: 0,
            previous: None,
            period,
            start: None,
            detector: GlitchDetector::default(),
        }
    }

    /// The handle that moves the camera.
    pub fn pose_handle(&self) -> PoseHandle {
        self.pose.clone()
    }

    /// Renders the next frame at `pose` (no pacing), stamped `timestamp_s`: a pure function of
    /// the camera's settings, the frame index, the pose and the previous frame's pose.
    pub fn render_at(&mut self, timestamp_s: f64, pose: &Pose) -> Frame {
        let seed = self.seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ self.index;
        self.index += 1;
        let frame = render_frame(
            &self.room,
            &self.scene,
            pose,
            &self.camera,
            &self.effects,
            seed,
            self.previous.as_ref(),
        );
        self.previous = Some(*pose);
        self.detector.observe(&frame.image);
        Frame {
            timestamp_s,
            image: frame.image,
            known_glitch: frame.glitch,
        }
    }

    /// The lens and image size.
    pub fn model(&self) -> &CameraModel {
        &self.camera
    }
}

impl SimCamera {
    /// This camera in lock-step: it renders exactly the poses sent through the returned
    /// [`PoseRequests`], in order (no pacing, no pose handle), and ends when that is dropped.
    pub fn lock_step(self) -> (LockStepCamera, PoseRequests) {
        let (tx, rx) = std::sync::mpsc::sync_channel(2);
        (
            LockStepCamera {
                camera: self,
                requests: rx,
            },
            PoseRequests(tx),
        )
    }
}

/// Where a [`LockStepCamera`]'s poses come from.
pub struct PoseRequests(std::sync::mpsc::SyncSender<(f64, Pose)>);

impl PoseRequests {
    /// Asks for a frame seen from `pose`, stamped `captured_unix_s` (waits while two requests
    /// are already queued); `false` if the camera is gone.
    pub fn send(&self, captured_unix_s: f64, pose: Pose) -> bool {
        self.0.send((captured_unix_s, pose)).is_ok()
    }
}

/// The simulator's camera driven frame by frame by the simulation ([`SimCamera::lock_step`]).
pub struct LockStepCamera {
    camera: SimCamera,
    requests: std::sync::mpsc::Receiver<(f64, Pose)>,
}

impl Camera for LockStepCamera {
    fn next_frame(&mut self) -> anyhow::Result<Option<Frame>> {
        Ok(self
            .requests
            .recv()
            .ok()
            .map(|(t, pose)| self.camera.render_at(t, &pose)))
    }

    fn glitch_stats(&self) -> GlitchStats {
        self.camera.glitch_stats()
    }

    fn describe(&self) -> String {
        "sim (lock-step)".into()
    }
}

impl Camera for SimCamera {
    fn next_frame(&mut self) -> anyhow::Result<Option<Frame>> {
        let start = *self.start.get_or_insert_with(Instant::now);
        let due = start + self.period.mul_f64(self.index as f64);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let pose = *self
            .pose
            .lock()
            .map_err(|_| anyhow::anyhow!("sim camera pose lock poisoned"))?;
        Ok(Some(self.render_at(unix_now_s(), &pose)))
    }

    fn glitch_stats(&self) -> GlitchStats {
        self.detector.stats()
    }

    fn describe(&self) -> String {
        "sim".into()
    }
}

/// Replays an image folder: a dataset split folder (with `poses.csv`: its files and timestamps)
/// or any folder of `.png`/`.jpg` files (sorted by name, at a fixed rate).
pub struct DirCamera {
    dir: PathBuf,
    files: Vec<(PathBuf, f64)>,
    next: usize,
    realtime: bool,
    start: Option<(Instant, f64)>,
    detector: GlitchDetector,
}

impl DirCamera {
    /// Lists the frames. `rate_hz` spaces a plain folder's frames; `realtime` paces the replay at
    /// the recorded intervals and stamps frames with Unix time, else frames come as fast as asked
    /// with their recorded timestamps.
    pub fn open(dir: &Path, rate_hz: f64, realtime: bool) -> anyhow::Result<Self> {
        let csv = dir.join(dataset::POSES_FILE);
        let files = if csv.is_file() {
            dataset::read_poses(&csv)?
                .into_iter()
                .map(|s| (dir.join(&s.file), s.timestamp_s))
                .collect()
        } else {
            let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
                .with_context(|| format!("camera dir:{}", dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                        matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg")
                    })
                })
                .collect();
            names.sort();
            let rate = if rate_hz > 0.0 { rate_hz } else { 30.0 };
            names
                .into_iter()
                .enumerate()
                .map(|(i, p)| (p, i as f64 / rate))
                .collect()
        };
        Ok(Self {
            dir: dir.to_path_buf(),
            files,
            next: 0,
            realtime,
            start: None,
            detector: GlitchDetector::default(),
        })
    }

    /// Frames in the folder.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    /// No frames at all.
    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }
}

impl Camera for DirCamera {
    fn next_frame(&mut self) -> anyhow::Result<Option<Frame>> {
        let Some((path, t)) = self.files.get(self.next).cloned() else {
            return Ok(None);
        };
        self.next += 1;
        let image = image::open(&path)
            .with_context(|| format!("reading frame {}", path.display()))?
            .to_rgb8();
        let timestamp_s = if self.realtime {
            let (start, t0) = *self.start.get_or_insert_with(|| (Instant::now(), t));
            let due = start + Duration::from_secs_f64((t - t0).max(0.0));
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
            unix_now_s()
        } else {
            t
        };
        self.detector.observe(&image);
        Ok(Some(Frame {
            timestamp_s,
            image,
            known_glitch: None,
        }))
    }

    fn glitch_stats(&self) -> GlitchStats {
        self.detector.stats()
    }

    fn describe(&self) -> String {
        format!("dir:{}", self.dir.display())
    }
}

/// Renderer throughput: `frames` frames of `width` x `height` from poses spread over the flight
/// area, on `threads` threads (each renders its share with the wireless camera effects).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Throughput {
    /// Images per second, all threads together.
    pub images_per_s: f64,
    /// Wall-clock milliseconds per image per thread.
    pub ms_per_image_per_thread: f64,
    /// Threads used.
    pub threads: usize,
}

/// Measures [`Throughput`] of the renderer (`blimp bench render`).
pub fn render_throughput(width: u32, height: u32, frames: usize, threads: usize) -> Throughput {
    let room = Room::default();
    let scene = SceneVariation::sample(&room, 5);
    let camera = CameraModel::with_size(width, height);
    let effects = Effects::wireless();
    let threads = threads.max(1);
    let per = frames.div_ceil(threads).max(1);
    let start = Instant::now();
    std::thread::scope(|s| {
        for t in 0..threads {
            let (room, scene, camera, effects) = (&room, &scene, &camera, &effects);
            s.spawn(move || {
                for i in 0..per {
                    let k = (t * per + i) as f64;
                    let pose = Pose {
                        position_ned_m: [
                            1.4 * (k * 0.37).sin(),
                            1.4 * (k * 0.23).cos(),
                            -1.0 - 1.5 * (0.5 + 0.5 * (k * 0.11).sin()),
                        ],
                        yaw_rad: (k * 0.7) % 6.2 - 3.1,
                        roll_rad: 0.03 * (k * 1.3).sin(),
                        pitch_rad: 0.03 * (k * 0.9).cos(),
                    };
                    let f = sim::render::render_frame(
                        room, scene, &pose, camera, effects, k as u64, None,
                    );
                    std::hint::black_box(f);
                }
            });
        }
    });
    let secs = start.elapsed().as_secs_f64();
    let total = (per * threads) as f64;
    Throughput {
        images_per_s: total / secs,
        ms_per_image_per_thread: 1000.0 * secs / per as f64,
        threads,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sim::render::{SplitMix, apply_glitch, draw_glitch};

    #[test]
    fn specs_parse_and_display() {
        assert_eq!("sim".parse::<CameraSpec>(), Ok(CameraSpec::Sim));
        assert_eq!(
            "dir:/tmp/x".parse::<CameraSpec>(),
            Ok(CameraSpec::Dir("/tmp/x".into()))
        );
        assert_eq!(
            "v4l2:/dev/video0".parse::<CameraSpec>(),
            Ok(CameraSpec::V4l2("/dev/video0".into()))
        );
        for bad in ["", "dir:", "usb:/dev/video0", "simulator"] {
            assert!(bad.parse::<CameraSpec>().is_err(), "{bad}");
        }
        assert_eq!(CameraSpec::Dir("a/b".into()).to_string(), "dir:a/b");
        assert!(open(&CameraSpec::V4l2("/dev/video9".into()), 30.0).is_err());
    }

    #[test]
    fn glitch_detector_finds_most_glitches_and_few_false_alarms() {
        let room = Room::default();
        let camera = CameraModel::with_size(64, 64);
        let scene = SceneVariation::default();
        let mut clean_alarms = 0;
        let mut caught = 0;
        let mut total = 0;
        for k in 0..40 {
            let pose = Pose {
                position_ned_m: [
                    1.2 * (k as f64 * 0.5).sin(),
                    1.2 * (k as f64 * 0.3).cos(),
                    -1.6,
                ],
                yaw_rad: k as f64 * 0.4 - 3.0,
                roll_rad: 0.02,
                pitch_rad: 0.0,
            };
            let prev_pose = Pose {
                yaw_rad: pose.yaw_rad - 0.3,
                ..pose
            };
            let prev = sim::render::render_frame(
                &room,
                &scene,
                &prev_pose,
                &camera,
                &Effects {
                    glitch_rate: 0.0,
                    ..Effects::wireless()
                },
                k,
                None,
            )
            .image;
            let clean = sim::render::render_frame(
                &room,
                &scene,
                &pose,
                &camera,
                &Effects {
                    glitch_rate: 0.0,
                    ..Effects::wireless()
                },
                k + 1000,
                None,
            )
            .image;
            let mut d = GlitchDetector::default();
            d.observe(&prev);
            if d.observe(&clean).is_some() {
                clean_alarms += 1;
            }
            let mut rng = SplitMix::new(k);
            let g = draw_glitch(
                &Effects {
                    glitch_rate: 1.0,
                    ..Effects::default()
                },
                64,
                64,
                &mut rng,
            )
            .expect("rate 1");
            let mut img = clean.clone();
            apply_glitch(&mut img, &g, Some(&prev), &mut rng);
            let mut d = GlitchDetector::default();
            d.observe(&prev);
            total += 1;
            if d.observe(&img).is_some() {
                caught += 1;
            }
        }
        assert!(
            clean_alarms <= 4,
            "{clean_alarms} false alarms in 40 clean frames"
        );
        assert!(caught >= 28, "caught {caught} of {total} glitches");
    }

    #[test]
    fn repair_undoes_most_rendered_tears_rolls_and_bands_and_leaves_clean_frames() {
        let room = Room::default();
        let camera = CameraModel::with_size(128, 128);
        let scene = SceneVariation::default();
        let effects = Effects {
            glitch_rate: 0.0,
            ..Effects::wireless()
        };
        let glitches = Effects {
            glitch_rate: 1.0,
            glitch_weights: sim::render::GlitchWeights {
                frozen: 0.0,
                ..Default::default()
            },
            ..Effects::default()
        };
        let diff = |a: &RgbImage, b: &RgbImage| vision::glitch::mean_abs_difference(a, b);
        // Per kind: (frames, frames whose difference from the clean frame the repair at least
        // halved, frames it made worse).
        let mut tally: std::collections::BTreeMap<&str, (u32, u32, u32)> = Default::default();
        let mut clean_touched = 0;
        let n = 90;
        for k in 0..n {
            let pose = Pose {
                position_ned_m: [
                    1.3 * (k as f64 * 0.7).sin(),
                    1.3 * (k as f64 * 0.45).cos(),
                    -1.0 - 0.01 * k as f64,
                ],
                yaw_rad: k as f64 * 0.37 - 3.0,
                roll_rad: 0.02,
                pitch_rad: -0.01,
            };
            let clean =
                sim::render::render_frame(&room, &scene, &pose, &camera, &effects, k, None).image;
            let mut untouched = clean.clone();
            if vision::glitch::repair(&mut untouched).is_some() {
                clean_touched += 1;
            }
            let mut rng = SplitMix::new(k + 7);
            let g = draw_glitch(&glitches, 128, 128, &mut rng).expect("rate 1");
            let mut img = clean.clone();
            apply_glitch(&mut img, &g, None, &mut rng);
            let before = diff(&img, &clean);
            vision::glitch::repair(&mut img);
            let after = diff(&img, &clean);
            // White bands change rows less than a tear's seam does: the repair finds some.
            let kind = match g {
                Glitch::Bands {
                    colour: [255, 255, 255],
                    ..
                } => "white bands",
                g => g.name(),
            };
            let t = tally.entry(kind).or_default();
            t.0 += 1;
            t.1 += u32::from(after <= 0.5 * before);
            t.2 += u32::from(after > before);
        }
        eprintln!("{tally:?}, {clean_touched} of {n} clean frames touched");
        for (kind, (frames, halved, worse)) in &tally {
            assert_eq!(
                *worse, 0,
                "{kind}: the repair made {worse} of {frames} worse"
            );
            if *kind == "white bands" {
                continue;
            }
            assert!(*frames >= 10, "{kind}: {frames} frames");
            assert!(
                f64::from(*halved) >= 0.85 * f64::from(*frames),
                "{kind}: the repair halved the damage in {halved} of {frames}"
            );
        }
        assert!(
            clean_touched <= n / 20,
            "{clean_touched} of {n} clean frames touched"
        );
    }

    #[test]
    fn sim_camera_renders_from_the_handle_pose() {
        let mut cam = SimCamera::new(
            Room::default(),
            SceneVariation::default(),
            CameraModel::with_size(32, 32),
            Effects::default(),
            1,
            0.0,
        );
        let a = cam.next_frame().expect("frame").expect("some");
        *cam.pose_handle().lock().expect("lock") = Pose::level(0.0, 0.0, 1.0, 2.0);
        let b = cam.next_frame().expect("frame").expect("some");
        assert_ne!(a.image, b.image);
        assert_eq!(cam.glitch_stats().frames, 2);
    }

    #[test]
    fn dir_camera_replays_a_folder_in_name_order() {
        let dir = tempfile::tempdir().expect("tempdir");
        for i in [2u8, 0, 1] {
            RgbImage::from_pixel(8, 8, image::Rgb([i * 50, 0, 0]))
                .save(dir.path().join(format!("f{i}.png")))
                .expect("save");
        }
        std::fs::write(dir.path().join("notes.txt"), "ignored").expect("write");
        let mut cam = DirCamera::open(dir.path(), 10.0, false).expect("open");
        assert_eq!(cam.len(), 3);
        let mut got = Vec::new();
        while let Some(f) = cam.next_frame().expect("frame") {
            got.push((f.timestamp_s, f.image.get_pixel(0, 0).0[0]));
        }
        assert_eq!(got, vec![(0.0, 0), (0.1, 50), (0.2, 100)]);
    }

    /// `cargo test --release -p blimp --lib render_throughput -- --ignored --nocapture`
    #[test]
    #[ignore = "benchmark; run in release"]
    fn render_throughput_224() {
        let threads = std::thread::available_parallelism().map_or(2, |n| n.get());
        for t in [1, threads] {
            let r = render_throughput(224, 224, 600, t);
            println!(
                "render 224x224 wireless effects, {t} thread(s): {:.0} images/s ({:.2} ms/image/thread)",
                r.images_per_s, r.ms_per_image_per_thread
            );
        }
    }
}
