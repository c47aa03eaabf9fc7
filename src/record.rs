//! `blimp record --camera SOURCE --truth ENDPOINT --out DIR`: records a dataset the paper's way,
//! pairing each camera frame with the motion-capture pose (ATT_POS_MOCAP or
//! VISION_POSITION_ESTIMATE) received on a MAVLink endpoint, interpolated to the frame's
//! timestamp.
//!
//! Clocks: truth poses are stamped with their arrival time on this host (Unix time), frames with
//! their capture time on this host (see [`crate::camera`]), so no clock needs syncing with the
//! motion-capture system; the link's latency (a few ms on a LAN) is the error. A frame is paired
//! when a truth pose arrived at most `--tolerance` before it and another at most `--tolerance`
//! after it (linear interpolation, yaw along the shorter arc); otherwise it is dropped and
//! counted. The frames are written in the dataset format of the `dataset` crate, one split and
//! one session per recording.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use anyhow::Context;
use dataset::{DatasetInfo, ImageFormat, ImageInfo, Sample, SplitWriter};
use link::endpoint::{Endpoint, EndpointSpec};
use mavlink::dialects::common::MavMessage;
use sim::render::Pose;

use crate::camera::{self, CameraSpec, Frame, unix_now_s};

/// `blimp record` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct RecordArgs {
    /// Camera source: sim, dir:PATH or v4l2:/dev/videoN.
    #[arg(long)]
    pub camera: CameraSpec,
    /// MAVLink endpoint the motion-capture poses arrive on (ATT_POS_MOCAP or
    /// VISION_POSITION_ESTIMATE), e.g. udpin:0.0.0.0:14560.
    #[arg(long)]
    pub truth: EndpointSpec,
    /// Dataset folder (created; `dataset.toml` is updated if it exists).
    #[arg(long)]
    pub out: PathBuf,
    /// Split to write (must not exist yet).
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Session number of this recording.
    #[arg(long, default_value_t = 0)]
    pub session: u32,
    /// Largest gap between a frame and the truth poses around it, s.
    #[arg(long, default_value_t = 0.05)]
    pub tolerance: f64,
    /// Frame rate of the `sim` source and of plain image folders, Hz.
    #[arg(long, default_value_t = 30.0)]
    pub rate: f64,
    /// Image format: jpeg or png.
    #[arg(long, default_value = "jpeg")]
    pub format: ImageFormat,
    /// Stop after this many frames from the camera.
    #[arg(long)]
    pub max_frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    pub duration: Option<f64>,
    /// No progress lines.
    #[arg(long, short)]
    pub quiet: bool,
}

/// One motion-capture pose and when it arrived.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthSample {
    /// Arrival time, s.
    pub t_s: f64,
    /// The pose.
    pub pose: Pose,
}

/// The outcome of pairing a frame with the truth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pairing {
    /// Interpolated pose.
    Paired(Pose),
    /// Not yet: a truth pose after the frame may still arrive.
    Pending,
    /// No truth pose within the tolerance on one side (or both).
    NoTruth,
}

/// Recent truth poses, in arrival order.
#[derive(Clone, Debug, Default)]
pub struct TruthBuffer {
    samples: VecDeque<TruthSample>,
}

fn lerp_angle(a: f64, b: f64, f: f64) -> f64 {
    let d = (b - a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    let r = (a + f * d).rem_euclid(std::f64::consts::TAU);
    if r > std::f64::consts::PI {
        r - std::f64::consts::TAU
    } else {
        r
    }
}

impl TruthBuffer {
    /// Adds a pose (older than the newest: inserted in time order).
    pub fn push(&mut self, s: TruthSample) {
        let at = self
            .samples
            .iter()
            .rposition(|x| x.t_s <= s.t_s)
            .map_or(0, |i| i + 1);
        self.samples.insert(at, s);
    }

    /// Forgets poses older than `t_s`, keeping the last one before it.
    pub fn prune(&mut self, t_s: f64) {
        while self.samples.len() > 1 && self.samples[1].t_s < t_s {
            self.samples.pop_front();
        }
    }

    /// Poses held.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// None held.
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Pairs a frame at `t_s` with the truth, `now_s` being the current time.
    pub fn pair(&self, t_s: f64, tolerance_s: f64, now_s: f64) -> Pairing {
        let after = self.samples.iter().position(|s| s.t_s >= t_s);
        let before = match after {
            Some(i) if self.samples[i].t_s == t_s => Some(i),
            Some(0) => None,
            Some(i) => Some(i - 1),
            None => self.samples.len().checked_sub(1),
        };
        let Some(b) = before else {
            return Pairing::NoTruth;
        };
        let a = self.samples[b];
        if t_s - a.t_s > tolerance_s {
            return Pairing::NoTruth;
        }
        let Some(i) = after else {
            return if now_s <= t_s + tolerance_s {
                Pairing::Pending
            } else {
                Pairing::NoTruth
            };
        };
        let c = self.samples[i];
        if c.t_s - t_s > tolerance_s {
            return Pairing::NoTruth;
        }
        if c.t_s <= a.t_s {
            return Pairing::Paired(c.pose);
        }
        let f = (t_s - a.t_s) / (c.t_s - a.t_s);
        let (p, q) = (a.pose, c.pose);
        let lerp = |x: f64, y: f64| x + f * (y - x);
        Pairing::Paired(Pose {
            position_ned_m: [
                lerp(p.position_ned_m[0], q.position_ned_m[0]),
                lerp(p.position_ned_m[1], q.position_ned_m[1]),
                lerp(p.position_ned_m[2], q.position_ned_m[2]),
            ],
            yaw_rad: lerp_angle(p.yaw_rad, q.yaw_rad, f),
            roll_rad: lerp(p.roll_rad, q.roll_rad),
            pitch_rad: lerp(p.pitch_rad, q.pitch_rad),
        })
    }
}

/// The motion-capture pose in a MAVLink message, if it carries one: ATT_POS_MOCAP (quaternion
/// w, x, y, z and NED position) or VISION_POSITION_ESTIMATE (NED position and Euler angles).
pub fn truth_pose(msg: &MavMessage) -> Option<Pose> {
    match msg {
        MavMessage::ATT_POS_MOCAP(m) => {
            let [w, x, y, z] = m.q.map(f64::from);
            let n = (w * w + x * x + y * y + z * z).sqrt();
            if !(n.is_finite() && n > 1e-6) {
                return None;
            }
            let (w, x, y, z) = (w / n, x / n, y / n, z / n);
            let roll = (2.0 * (w * x + y * z)).atan2(1.0 - 2.0 * (x * x + y * y));
            let pitch = (2.0 * (w * y - z * x)).clamp(-1.0, 1.0).asin();
            let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
            finite(Pose {
                position_ned_m: [f64::from(m.x), f64::from(m.y), f64::from(m.z)],
                yaw_rad: yaw,
                roll_rad: roll,
                pitch_rad: pitch,
            })
        }
        MavMessage::VISION_POSITION_ESTIMATE(m) => finite(Pose {
            position_ned_m: [f64::from(m.x), f64::from(m.y), f64::from(m.z)],
            yaw_rad: f64::from(m.yaw),
            roll_rad: f64::from(m.roll),
            pitch_rad: f64::from(m.pitch),
        }),
        _ => None,
    }
}

fn finite(p: Pose) -> Option<Pose> {
    let all = p
        .position_ned_m
        .iter()
        .chain([&p.yaw_rad, &p.roll_rad, &p.pitch_rad])
        .all(|v| v.is_finite());
    all.then_some(p)
}

/// Counts of one recording.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RecordStats {
    /// Frames from the camera.
    pub frames: u64,
    /// Frames written with a pose.
    pub recorded: u64,
    /// Frames dropped: no truth pose within the tolerance.
    pub dropped_no_truth: u64,
    /// Frames dropped: a different size from the first frame.
    pub dropped_size: u64,
    /// Truth poses received.
    pub truth_poses: u64,
}

/// Runs `blimp record`.
pub fn run(args: &RecordArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.tolerance > 0.0 && args.tolerance.is_finite(),
        "--tolerance must be > 0"
    );
    let split_dir = args.out.join(&args.split);
    anyhow::ensure!(
        !split_dir.join(dataset::POSES_FILE).exists(),
        "{} already holds a recording; choose another --split",
        split_dir.display()
    );
    let stop = Arc::new(AtomicBool::new(false));
    {
        let s = stop.clone();
        // A second handler (another command in the same process) is not an error worth failing on.
        let _ = ctrlc::set_handler(move || s.store(true, Ordering::Relaxed));
    }
    let mut endpoint = Endpoint::open(&args.truth)
        .with_context(|| format!("opening the truth endpoint {}", args.truth))?;
    match endpoint.local_addr() {
        Some(addr) => println!("truth: {} on {addr}", args.truth),
        None => println!("truth: {}", args.truth),
    }
    let (cam, pose_handle) = camera::open(&args.camera, args.rate)?;
    println!("camera: {}", cam.describe());
    // The camera runs on its own thread, so a slow source never delays the truth endpoint.
    let (tx, rx) = mpsc::sync_channel::<anyhow::Result<Frame>>(256);
    let cam_stop = stop.clone();
    let max_frames = args.max_frames;
    let cam_thread = std::thread::spawn(move || {
        let mut cam = cam;
        let mut n = 0u64;
        while !cam_stop.load(Ordering::Relaxed) && max_frames.is_none_or(|m| n < m) {
            match cam.next_frame() {
                Ok(Some(f)) => {
                    n += 1;
                    if tx.send(Ok(f)).is_err() {
                        break;
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    let _ = tx.send(Err(e));
                    break;
                }
            }
        }
        cam.glitch_stats()
    });

    let mut stats = RecordStats::default();
    let mut truth = TruthBuffer::default();
    let mut pending: VecDeque<Frame> = VecDeque::new();
    let mut writer: Option<(SplitWriter, ImageInfo)> = None;
    let mut raw = Vec::new();
    let started = Instant::now();
    let mut camera_done = false;
    let mut camera_error = None;
    let mut last_report = Instant::now();
    loop {
        raw.clear();
        endpoint
            .poll_recv(&mut raw)
            .with_context(|| format!("reading {}", args.truth))?;
        let now = unix_now_s();
        for f in &raw {
            if let Ok((_, msg)) = f.decode()
                && let Some(pose) = truth_pose(&msg)
            {
                stats.truth_poses += 1;
                truth.push(TruthSample { t_s: now, pose });
                if let Some(h) = &pose_handle
                    && let Ok(mut p) = h.lock()
                {
                    *p = pose;
                }
            }
        }
        loop {
            match rx.try_recv() {
                Ok(Ok(frame)) => {
                    stats.frames += 1;
                    pending.push_back(frame);
                }
                Ok(Err(e)) => {
                    camera_error = Some(e);
                    camera_done = true;
                    break;
                }
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => {
                    camera_done = true;
                    break;
                }
            }
        }
        let now = unix_now_s();
        while let Some(frame) = pending.front() {
            match truth.pair(frame.timestamp_s, args.tolerance, now) {
                Pairing::Pending => break,
                Pairing::NoTruth => {
                    stats.dropped_no_truth += 1;
                    pending.pop_front();
                }
                Pairing::Paired(pose) => {
                    let Some(frame) = pending.pop_front() else {
                        break;
                    };
                    if writer.is_none() {
                        let image = ImageInfo {
                            width_px: frame.image.width(),
                            height_px: frame.image.height(),
                            format: args.format,
                        };
                        writer =
                            Some((SplitWriter::create(&args.out, &args.split, &image)?, image));
                    }
                    let Some((w, image)) = writer.as_mut() else {
                        break;
                    };
                    if frame.image.dimensions() != (image.width_px, image.height_px) {
                        stats.dropped_size += 1;
                        continue;
                    }
                    let sample = Sample {
                        file: String::new(),
                        timestamp_s: frame.timestamp_s,
                        position_ned_m: pose.position_ned_m,
                        yaw_rad: pose.yaw_rad,
                        roll_rad: pose.roll_rad,
                        pitch_rad: pose.pitch_rad,
                        session: args.session,
                    };
                    w.write_image(sample, &frame.image)?;
                    stats.recorded += 1;
                }
            }
        }
        if let Some(f) = pending.front() {
            truth.prune(f.timestamp_s - args.tolerance);
        } else {
            truth.prune(now - args.tolerance);
        }
        if !args.quiet && last_report.elapsed() >= Duration::from_secs(5) {
            last_report = Instant::now();
            eprintln!(
                "{} frames, {} recorded, {} without truth, {} truth poses",
                stats.frames, stats.recorded, stats.dropped_no_truth, stats.truth_poses
            );
        }
        if args
            .duration
            .is_some_and(|d| started.elapsed().as_secs_f64() >= d)
        {
            stop.store(true, Ordering::Relaxed);
        }
        if (camera_done || stop.load(Ordering::Relaxed)) && pending.is_empty() {
            break;
        }
        if stop.load(Ordering::Relaxed) && camera_done {
            // Give the last frames their tolerance to find a truth pose after them.
            if pending
                .back()
                .is_some_and(|f| unix_now_s() > f.timestamp_s + args.tolerance + 0.1)
            {
                stats.dropped_no_truth += pending.len() as u64;
                pending.clear();
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    stop.store(true, Ordering::Relaxed);
    drop(rx);
    let glitches = cam_thread
        .join()
        .map_err(|_| anyhow::anyhow!("the camera thread panicked"))?;
    if let Some(e) = camera_error {
        return Err(e.context(format!("camera {}", args.camera)));
    }
    let Some((w, image)) = writer else {
        anyhow::bail!(
            "no frame was paired with a truth pose ({} frames, {} truth poses on {}): nothing written",
            stats.frames,
            stats.truth_poses,
            args.truth
        );
    };
    let split = w.finish()?;
    let info_path = args.out.join(dataset::INFO_FILE);
    let mut info = if info_path.exists() {
        let existing: DatasetInfo = toml::from_str(
            &std::fs::read_to_string(&info_path)
                .with_context(|| format!("reading {}", info_path.display()))?,
        )
        .with_context(|| format!("parsing {}", info_path.display()))?;
        anyhow::ensure!(
            existing.image == image,
            "{}: the dataset's frames are {:?}, this recording's {:?}",
            info_path.display(),
            existing.image,
            image
        );
        existing
    } else {
        DatasetInfo::new(image, "recorded")
    };
    let mut rec = toml::Table::new();
    rec.insert(
        "camera".into(),
        toml::Value::String(args.camera.to_string()),
    );
    rec.insert("truth".into(), toml::Value::String(args.truth.to_string()));
    rec.insert("tolerance_s".into(), toml::Value::Float(args.tolerance));
    rec.insert("frames".into(), toml::Value::Integer(stats.frames as i64));
    rec.insert(
        "recorded".into(),
        toml::Value::Integer(stats.recorded as i64),
    );
    rec.insert(
        "dropped_no_truth".into(),
        toml::Value::Integer(stats.dropped_no_truth as i64),
    );
    rec.insert(
        "dropped_size".into(),
        toml::Value::Integer(stats.dropped_size as i64),
    );
    rec.insert(
        "truth_poses".into(),
        toml::Value::Integer(stats.truth_poses as i64),
    );
    rec.insert(
        "glitched_frames".into(),
        toml::Value::Integer(glitches.glitched() as i64),
    );
    info.generator
        .insert(format!("record_{}", args.split), toml::Value::Table(rec));
    info.splits.insert(args.split.clone(), split);
    dataset::write_info(&args.out, &info)?;
    println!(
        "recorded {} of {} frames into {} (split {}, session {}); dropped {} without a truth pose within {} s, {} of another size; {} truth poses; camera glitches: {}",
        stats.recorded,
        stats.frames,
        args.out.display(),
        args.split,
        args.session,
        stats.dropped_no_truth,
        args.tolerance,
        stats.dropped_size,
        stats.truth_poses,
        glitches
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use mavlink::dialects::common::{ATT_POS_MOCAP_DATA, VISION_POSITION_ESTIMATE_DATA};

    use super::*;

    fn at(t_s: f64, x: f64, yaw: f64) -> TruthSample {
        TruthSample {
            t_s,
            pose: Pose {
                position_ned_m: [x, 2.0 * x, -1.5],
                yaw_rad: yaw,
                roll_rad: 0.1 * x,
                pitch_rad: 0.0,
            },
        }
    }

    #[test]
    fn pairs_by_interpolating_between_the_neighbours() {
        let mut b = TruthBuffer::default();
        b.push(at(10.0, 0.0, 0.0));
        b.push(at(10.02, 1.0, 0.2));
        match b.pair(10.005, 0.05, 11.0) {
            Pairing::Paired(p) => {
                assert!(
                    (p.position_ned_m[0] - 0.25).abs() < 1e-9
                        && (p.position_ned_m[1] - 0.5).abs() < 1e-9
                );
                assert!((p.yaw_rad - 0.05).abs() < 1e-9 && (p.roll_rad - 0.025).abs() < 1e-9);
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(
            b.pair(10.0, 0.05, 11.0),
            Pairing::Paired(at(10.0, 0.0, 0.0).pose)
        );
    }

    #[test]
    fn yaw_interpolates_across_pi() {
        let mut b = TruthBuffer::default();
        b.push(at(0.0, 0.0, 3.1));
        b.push(at(0.02, 0.0, -3.1));
        let Pairing::Paired(p) = b.pair(0.01, 0.05, 1.0) else {
            panic!("paired")
        };
        assert!(
            (p.yaw_rad.abs() - std::f64::consts::PI).abs() < 1e-6,
            "{}",
            p.yaw_rad
        );
    }

    #[test]
    fn frames_without_truth_within_tolerance_are_dropped_or_wait() {
        let mut b = TruthBuffer::default();
        assert_eq!(b.pair(1.0, 0.05, 2.0), Pairing::NoTruth, "no truth at all");
        b.push(at(10.0, 0.0, 0.0));
        assert_eq!(
            b.pair(9.99, 0.05, 10.0),
            Pairing::NoTruth,
            "frame before the first truth"
        );
        assert_eq!(
            b.pair(10.01, 0.05, 10.02),
            Pairing::Pending,
            "the next truth may still come"
        );
        assert_eq!(
            b.pair(10.01, 0.05, 10.07),
            Pairing::NoTruth,
            "it did not come in time"
        );
        b.push(at(10.3, 1.0, 0.0));
        assert_eq!(
            b.pair(10.15, 0.05, 11.0),
            Pairing::NoTruth,
            "a gap in the truth"
        );
        assert!(matches!(b.pair(10.28, 0.05, 11.0), Pairing::NoTruth));
        b.push(at(10.32, 1.0, 0.0));
        assert!(matches!(b.pair(10.31, 0.05, 11.0), Pairing::Paired(_)));
        // Out-of-order arrival is sorted in.
        b.push(at(10.31, 5.0, 0.0));
        assert_eq!(
            b.pair(10.31, 0.05, 11.0),
            Pairing::Paired(at(10.31, 5.0, 0.0).pose)
        );
        b.prune(10.31);
        assert_eq!(b.len(), 3);
    }

    #[test]
    fn mocap_messages_become_poses() {
        let yaw = 0.7f64;
        let q = [(yaw / 2.0).cos() as f32, 0.0, 0.0, (yaw / 2.0).sin() as f32];
        let m = MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA {
            q,
            x: 0.5,
            y: -0.25,
            z: -1.75,
            ..Default::default()
        });
        let p = truth_pose(&m).expect("pose");
        assert!(
            (p.yaw_rad - yaw).abs() < 1e-6
                && p.roll_rad.abs() < 1e-6
                && (p.position_ned_m[2] + 1.75).abs() < 1e-6
        );
        let v = MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
            x: 1.0,
            y: 2.0,
            z: -1.0,
            roll: 0.1,
            pitch: -0.05,
            yaw: -2.0,
            ..Default::default()
        });
        let p = truth_pose(&v).expect("pose");
        assert_eq!(p.position_ned_m, [1.0, 2.0, -1.0]);
        assert!((p.yaw_rad + 2.0).abs() < 1e-6);
        let zero = MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA::default());
        assert!(
            truth_pose(&zero).is_none(),
            "a zero quaternion is not a pose"
        );
    }
}
