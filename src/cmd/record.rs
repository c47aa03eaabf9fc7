//! `blimp record --camera SOURCE --truth ENDPOINT --out DIR`: records a dataset the paper's way,
//! pairing each camera frame with the motion-capture pose (ATT_POS_MOCAP or
//! VISION_POSITION_ESTIMATE) received on a MAVLink endpoint, interpolated to the frame's
//! timestamp.
//!
//! Clocks and pairing are [`runtime::mocap`]'s: a frame is paired when a truth pose was sent at
//! most `--tolerance` before it and another at most `--tolerance` after it (linear
//! interpolation, yaw along the shorter arc); otherwise it is dropped and counted. The frames
//! are written in the dataset format of the `dataset` crate: each recording is one session of
//! a split, created by the first recording and added to by the next ones (`--session`).

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use dataset::{DatasetInfo, ImageFormat, ImageInfo, PoseRow, SplitWriter};
use link::endpoint::{Endpoint, EndpointSpec};

use runtime::camera::{self, CameraSpec, CameraWorker, Frame, GlitchStats, WorkerMsg, unix_now_s};
use runtime::mocap::{Pairing, TruthTrack};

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
    /// Split to write. A split that exists gets this recording added to it as another session
    /// (its frames are kept; `--session` must be new to it).
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Session number of this recording (one per walk: `blimp adapt` holds a whole session
    /// out to validate on).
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
    /// Keep at most one frame every SECONDS of camera time (default: every frame, 33 ms apart
    /// at 30 Hz). The same number of images taken over a longer walk sees more places: in two
    /// evaluation rooms, 10,000 frames 0.5 s apart adapted to 7.7 and 7.4 cm where 10,000
    /// taken 0.2 s apart reached 10.3 and 8.9 cm (BENCHMARKS.md, "Adapting to a new room").
    #[arg(long, value_name = "SECONDS")]
    pub every: Option<f64>,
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
    /// Frames left out by `--every`: taken too soon after the last one written.
    pub thinned: u64,
    /// Truth poses received.
    pub truth_poses: u64,
}

/// Runs `blimp record`.
pub fn run(args: &RecordArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.tolerance > 0.0 && args.tolerance.is_finite(),
        "--tolerance must be > 0"
    );
    anyhow::ensure!(
        args.every.is_none_or(|s| s > 0.0 && s.is_finite()),
        "--every must be > 0 s"
    );
    // Another session into an existing split: check the split and the session number before
    // the camera starts.
    let poses = args.out.join(&args.split).join(dataset::POSES_FILE);
    let info_path = args.out.join(dataset::INFO_FILE);
    if poses.exists() {
        let rows = dataset::read_poses(&poses)
            .with_context(|| format!("--split {} exists but cannot be added to", args.split))?;
        let mut sessions: Vec<u32> = rows.iter().map(|r| r.session).collect();
        sessions.sort_unstable();
        sessions.dedup();
        anyhow::ensure!(
            !sessions.contains(&args.session),
            "{} already holds session {} (sessions {sessions:?}); pass another --session",
            poses.display(),
            args.session
        );
    }
    // The frame size of the dataset this adds to (an existing split needs its dataset.toml):
    // checked at the first frame, before anything is written.
    let existing = if poses.exists() || info_path.exists() {
        Some(dataset::read_info(&args.out)?.image)
    } else {
        None
    };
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
    let mut worker = CameraWorker::start(cam, |frame| frame, args.max_frames, 256)?;
    let mut glitches = GlitchStats::default();

    let mut stats = RecordStats::default();
    let mut truth = TruthTrack::default();
    let mut pending: VecDeque<Frame> = VecDeque::new();
    let mut writer: Option<(SplitWriter, ImageInfo)> = None;
    // Camera time of the last frame written, for --every.
    let mut last_written_s: Option<f64> = None;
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
                && let Some(pose) = truth.receive(&msg, now)
            {
                stats.truth_poses += 1;
                if let Some(h) = &pose_handle
                    && let Ok(mut p) = h.lock()
                {
                    *p = pose;
                }
            }
        }
        while let Some(msg) = worker.try_recv() {
            match msg {
                WorkerMsg::Frame { item, glitches: g } => {
                    stats.frames += 1;
                    glitches = g;
                    pending.push_back(item);
                }
                WorkerMsg::Ended(err) => {
                    camera_error = err.map(|e| anyhow::anyhow!(e));
                    camera_done = true;
                    break;
                }
            }
        }
        if stop.load(Ordering::Relaxed) {
            worker.request_stop();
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
                        if let Some(dataset_image) = existing {
                            anyhow::ensure!(
                                dataset_image == image,
                                "{}: the dataset's frames are {dataset_image:?}, this camera's {image:?}: nothing added",
                                info_path.display()
                            );
                        }
                        writer =
                            Some((SplitWriter::append(&args.out, &args.split, &image)?, image));
                    }
                    let Some((w, image)) = writer.as_mut() else {
                        break;
                    };
                    if frame.image.dimensions() != (image.width_px, image.height_px) {
                        stats.dropped_size += 1;
                        continue;
                    }
                    if let (Some(every), Some(last)) = (args.every, last_written_s)
                        && frame.timestamp_s - last < every
                    {
                        stats.thinned += 1;
                        continue;
                    }
                    let sample = PoseRow {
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
                    last_written_s = Some(frame.timestamp_s);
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
    let glitches = worker.finish().unwrap_or(glitches);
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
    let mut info = if info_path.exists() {
        let existing = dataset::read_info(&args.out)?;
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
    if let Some(every) = args.every {
        rec.insert("every_s".into(), toml::Value::Float(every));
    }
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
    rec.insert("thinned".into(), toml::Value::Integer(stats.thinned as i64));
    rec.insert(
        "truth_poses".into(),
        toml::Value::Integer(stats.truth_poses as i64),
    );
    rec.insert(
        "glitched_frames".into(),
        toml::Value::Integer(glitches.glitched() as i64),
    );
    info.generator.insert(
        format!("record_{}_session{}", args.split, args.session),
        toml::Value::Table(rec),
    );
    info.splits.insert(args.split.clone(), split);
    dataset::write_info(&args.out, &info)?;
    println!(
        "recorded {} of {} frames into {} (split {}, session {}); dropped {} without a truth pose within {} s, {} of another size; {} left out by --every; {} truth poses; camera glitches: {}",
        stats.recorded,
        stats.frames,
        args.out.display(),
        args.split,
        args.session,
        stats.dropped_no_truth,
        args.tolerance,
        stats.dropped_size,
        stats.thinned,
        stats.truth_poses,
        glitches
    );
    Ok(())
}
