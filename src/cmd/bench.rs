//! `blimp bench`: the performance figures of BENCHMARKS.md, measured on this machine.
//!
//! - `control`: one control step (estimator update + autopilot: PIDs, navigator, mixer), ns.
//! - `sim`: the paper's experiment with truth localization and no MAVLink, at maximum speed on
//!   one thread: simulated seconds per wall-clock second.
//! - `pose-latency`: pose handed to the vehicle -> LOCAL_POSITION_NED datagram received by a
//!   UDP socket on loopback, µs.
//! - `pipeline`: `blimp fly` end to end on a 30 Hz replayed camera (frame capture -> pose flown
//!   and published, ms; fixes per second), and the simulation's real-time factor with the CNN.
//!
//! Each figure is the median of `--runs` runs (the machine is noisy); the spread is printed too.

use std::net::UdpSocket;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::Context;
use autopilot::{Autopilot, AutopilotConfig, Estimator, EstimatorConfig, Measurement, Step};
use link::frame::FrameDecoder;
use link::router::GcsLinks;
use mavlink::dialects::common::MavMessage;
use vehicle::params::Settings;
use vehicle::{StepInput, Vehicle, VehicleConfig};

use runtime::config::Config;
use runtime::experiment::{ExperimentOptions, square_corners};
use runtime::sitl::{SitlOptions, Speed};

pub mod robustness;

/// Which benchmark.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Which {
    /// Every benchmark.
    All,
    /// Control loop step.
    Control,
    /// Simulation speed.
    Sim,
    /// Pose-to-wire latency.
    PoseLatency,
    /// 500-item mission upload and download over loopback UDP.
    Mission,
    /// Sustained MAVLink messages in and out, with the pose stream.
    Throughput,
    /// Camera renderer, 224x224 with the wireless-camera effects, 1 and 2 threads.
    Render,
    /// The shipped CNN: one-image inference.
    Cnn,
    /// The control loop under attack (floods, bursts, many peers): worst and p99 control-step
    /// lateness and pose-stream gaps per attack; memory growth per simulated hour of serving.
    Robustness,
    /// The localization pipeline end to end: `blimp fly` with a 30 Hz replayed camera and the
    /// gondola emulator on UDP (frame capture -> pose used and published), and `blimp sim`
    /// with the CNN in the loop (real-time factor).
    Pipeline,
}

/// `blimp bench` arguments.
#[derive(Clone, Debug, clap::Args)]
pub struct BenchArgs {
    /// Which benchmark.
    #[arg(value_enum, default_value = "all")]
    pub which: Which,
    /// Runs per figure (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub runs: usize,
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    if v.is_empty() {
        f64::NAN
    } else {
        v[((v.len() - 1) as f64 * p).round() as usize]
    }
}

/// Runs the chosen benchmarks and prints their figures.
pub fn run(args: &BenchArgs) -> anyhow::Result<()> {
    let runs = args.runs.max(1);
    let all = args.which == Which::All;
    if all || args.which == Which::Control {
        let mut per_run: Vec<f64> = (0..runs).map(|_| control_step_ns(20_000)).collect();
        let (lo, hi) = (
            per_run.iter().copied().fold(f64::INFINITY, f64::min),
            per_run.iter().copied().fold(0.0, f64::max),
        );
        println!(
            "control step (estimator + PIDs + navigator + mixer): median {:.2} µs per step over {runs} runs of 20000 steps (min {:.2}, max {:.2})",
            median(&mut per_run) / 1000.0,
            lo / 1000.0,
            hi / 1000.0
        );
    }
    if all || args.which == Which::Sim {
        let mut factors = Vec::new();
        for i in 0..runs {
            factors.push(sim_speed(
                i as u64 + 1,
                runtime::localization::LocalizationMode::Truth,
            )?);
        }
        let (lo, hi) = (
            factors.iter().copied().fold(f64::INFINITY, f64::min),
            factors.iter().copied().fold(0.0, f64::max),
        );
        println!(
            "simulation, truth localization, 1 lap, one thread: median {:.0}x real time over {runs} runs (min {lo:.0}x, max {hi:.0}x)",
            median(&mut factors)
        );
    }
    if all || args.which == Which::PoseLatency {
        let mut medians = Vec::new();
        let mut p99s = Vec::new();
        for _ in 0..runs {
            let (m, p) = pose_latency_us(2000)?;
            medians.push(m);
            p99s.push(p);
        }
        println!(
            "pose-to-wire latency (vehicle step -> LOCAL_POSITION_NED received over UDP loopback): median {:.1} µs, p99 {:.1} µs (medians over {runs} runs of 2000)",
            median(&mut medians),
            median(&mut p99s)
        );
    }
    if all || args.which == Which::Render {
        for threads in [1, 2] {
            let mut rates: Vec<f64> = (0..runs)
                .map(|_| runtime::camera::render_throughput(224, 224, 200, threads).images_per_s)
                .collect();
            println!(
                "renderer 224x224 with wireless-camera effects, {threads} thread(s): median {:.0} images/s over {runs} runs of 200",
                median(&mut rates)
            );
        }
    }
    if all || args.which == Which::Cnn {
        let net = runtime::cnn::load_model(&runtime::cnn::default_model_path())?;
        let [h, w] = net.input_hw();
        let mut ms = Vec::new();
        for _ in 0..runs {
            ms.push(vision::bench_inference(&net, 1, 10, 100)?.median_ms);
        }
        println!(
            "shipped CNN ({w}x{h}), one image: median {:.2} ms = {:.0} Hz (medians of {runs} runs of 100)",
            median(&mut ms),
            1000.0 / median(&mut ms)
        );
    }
    if all || args.which == Which::Pipeline {
        let (mut med, mut p99, mut rate) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..runs.min(3) {
            let r = fly_pipeline(8.0, i as u64)?;
            med.push(r.latency_ms.median);
            p99.push(r.latency_ms.p99);
            rate.push(r.localization_rate_hz);
        }
        println!(
            "localization pipeline (blimp fly, 30 Hz replayed camera, shipped CNN, emulator on UDP): frame capture -> pose median {:.2} ms, p99 {:.2} ms; {:.1} fixes/s sustained (medians of {} runs of 8 s)",
            median(&mut med),
            median(&mut p99),
            median(&mut rate),
            runs.min(3)
        );
        let mut factors = Vec::new();
        for i in 0..runs.min(3) {
            factors.push(sim_speed(
                i as u64 + 1,
                runtime::localization::LocalizationMode::Cnn,
            )?);
        }
        println!(
            "simulation with the CNN in the loop (render + CNN per 30 Hz frame), 1 lap: median {:.1}x real time over {} runs",
            median(&mut factors),
            runs.min(3)
        );
    }
    if all || args.which == Which::Mission {
        let (mut up, mut down) = (Vec::new(), Vec::new());
        for _ in 0..runs {
            let (u, d) = mission_transfer_ms(500)?;
            up.push(u);
            down.push(d);
        }
        println!(
            "500-item mission over loopback UDP: upload median {:.0} ms, download median {:.0} ms ({runs} runs)",
            median(&mut up),
            median(&mut down)
        );
    }
    if all || args.which == Which::Robustness {
        println!(
            "robustness (blimp serve in real time, udpin loopback, a heartbeat GCS receiving; 3 s of each attack; medians of {} runs):",
            runs.min(3)
        );
        println!(
            "| attack | steps | worst step ms | p99 step ms | worst pose gap ms | p99 pose gap ms |"
        );
        println!("|---|---|---|---|---|---|");
        for name in robustness::ATTACKS {
            let mut f: Vec<robustness::AttackFigures> = Vec::new();
            for i in 0..runs.min(3) {
                f.push(robustness::attack(name, 3.0, i as u64 + 1)?);
            }
            let col = |g: fn(&robustness::AttackFigures) -> f64| {
                let mut v: Vec<f64> = f.iter().map(g).collect();
                median(&mut v)
            };
            println!(
                "| {name} | {:.0} | {:.1} | {:.1} | {:.0} | {:.0} |",
                col(|a| a.steps as f64),
                col(|a| a.worst_step_ms),
                col(|a| a.p99_step_ms),
                col(|a| a.worst_pose_gap_ms),
                col(|a| a.p99_pose_gap_ms)
            );
        }
        let kb = robustness::memory_kb_per_hour(240.0)?;
        println!(
            "memory while serving: {kb:.0} kB per simulated hour (RSS from the 2nd to the 4th simulated hour at full speed)"
        );
    }
    if all || args.which == Which::Throughput {
        let (mut ins, mut outs, mut poses) = (Vec::new(), Vec::new(), Vec::new());
        for _ in 0..runs.min(3) {
            let (i, o, p) = throughput(5000, 3.0)?;
            ins.push(i);
            outs.push(o);
            poses.push(p);
        }
        println!(
            "throughput: {:.0} msg/s in, {:.0} answers/s out, LOCAL_POSITION_NED {:.1} Hz meanwhile (medians of {} runs of 3 s)",
            median(&mut ins),
            median(&mut outs),
            median(&mut poses),
            runs.min(3)
        );
    }
    Ok(())
}

/// Mean ns per control step over `n` steps of a simulated square flight (kinematic: the pose
/// follows the target, so every branch of the controllers runs).
pub fn control_step_ns(n: usize) -> f64 {
    let mut ap = Autopilot::new(AutopilotConfig::default());
    let corners = square_corners(1.8);
    let steps: Vec<Step> = (0..100u16)
        .map(|i| Step::Waypoint {
            seq: i,
            target_ned_m: corners[usize::from(i) % 4],
            acceptance_radius_m: None,
            hold_s: 0.0,
            yaw_rad: None,
        })
        .collect();
    ap.set_mission(steps);
    let mut est = Estimator::new(EstimatorConfig::default());
    let mut pos = [0.0f64, 0.0, -1.8];
    let mut yaw = 0.0f64;
    let dt = Duration::from_secs_f64(1.0 / 30.0);
    let mut now = Duration::ZERO;
    est.update(
        now,
        Measurement {
            xy_m: Some([0.0, 0.0]),
            yaw_rad: Some(0.0),
            height_m: Some(1.8),
            ..Measurement::default()
        },
    );
    ap.arm(&est.estimate(now));
    let _ = ap.start_mission(None);
    let start = Instant::now();
    for _ in 0..n {
        now += dt;
        est.update(
            now,
            Measurement {
                xy_m: Some([pos[0], pos[1]]),
                yaw_rad: Some(yaw),
                height_m: Some(-pos[2]),
                ..Measurement::default()
            },
        );
        let pose = est.estimate(now);
        let out = ap.update(now, &pose);
        // Crude kinematics so the state keeps changing.
        pos[0] += 0.3 * yaw.cos() * dt.as_secs_f64() * f64::from(out.controls[0] + out.controls[1]);
        pos[1] += 0.3 * yaw.sin() * dt.as_secs_f64() * f64::from(out.controls[0] + out.controls[1]);
        yaw = autopilot::wrap_pi(
            yaw + 2.0 * dt.as_secs_f64() * f64::from(out.controls[0] - out.controls[1]),
        );
        std::hint::black_box(&out);
    }
    start.elapsed().as_nanos() as f64 / n as f64
}

/// Simulated seconds per wall second for one lap of the experiment.
pub fn sim_speed(
    seed: u64,
    localization: runtime::localization::LocalizationMode,
) -> anyhow::Result<f64> {
    let dir = std::env::temp_dir().join(format!("blimp-bench-{}", std::process::id()));
    let opts = ExperimentOptions {
        sitl: SitlOptions::offline(Config::default(), seed, localization),
        laps: 1,
        out_dir: dir.clone(),
        max_sim_time_s: 300.0,
        progress: false,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let start = Instant::now();
    let report = runtime::experiment::run(&opts, &stop)?;
    let wall = start.elapsed().as_secs_f64();
    let _ = std::fs::remove_dir_all(&dir);
    anyhow::ensure!(
        report.success,
        "benchmark flight failed: {:?}",
        report.failure
    );
    // The report's wall time includes writing the plot; use the flight loop's simulated time
    // over the whole wall time (conservative).
    Ok(report.flight_time_s / wall)
}

/// `blimp fly` for `seconds` with a 30 Hz replay of frames rendered at the shipped model's size
/// from poses spread over the flight area, and the gondola emulator on loopback UDP.
pub fn fly_pipeline(seconds: f64, seed: u64) -> anyhow::Result<runtime::fly::FlyReport> {
    use sim::render::{CameraModel, Pose, Room, SceneVariation, render};
    let model = runtime::cnn::default_model_path();
    let [h, w] = runtime::cnn::load_model(&model)?.input_hw();
    let dir = std::env::temp_dir().join(format!("blimp-bench-fly-{}", std::process::id()));
    let frames = dir.join("frames");
    std::fs::create_dir_all(&frames).with_context(|| format!("creating {}", frames.display()))?;
    let room = Room::default();
    let camera = CameraModel::with_size(w as u32, h as u32);
    let n = (seconds * 30.0).ceil() as usize + 30;
    let mut rng = sim::render::SplitMix::new(seed);
    for i in 0..n {
        let pose = Pose {
            position_ned_m: [
                3.0 * rng.unit() - 1.5,
                3.0 * rng.unit() - 1.5,
                -1.0 - 1.5 * rng.unit(),
            ],
            yaw_rad: std::f64::consts::TAU * rng.unit() - std::f64::consts::PI,
            roll_rad: 0.0,
            pitch_rad: 0.0,
        };
        render(&room, &SceneVariation::default(), &pose, &camera)
            .save(frames.join(format!("{i:05}.png")))
            .context("writing a benchmark frame")?;
    }
    let emulator_end =
        link::endpoint::Endpoint::open(&"udpin:127.0.0.1:0".parse().map_err(anyhow::Error::msg)?)?;
    let addr = emulator_end.local_addr().context("emulator address")?;
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let emulator = std::thread::spawn(move || {
        runtime::emulator::run_on(
            emulator_end,
            sim::SimConfig::default(),
            seed,
            &s,
            Duration::from_millis(2),
            None,
        )
    });
    let opts = runtime::fly::FlyOptions {
        bridge: runtime::bridge::BridgeOptions::new(Config::default()),
        gondola: format!("udpout:{addr}")
            .parse()
            .map_err(anyhow::Error::msg)?,
        camera: format!("dir:{}", frames.display())
            .parse()
            .map_err(anyhow::Error::msg)?,
        model,
        truth: None,
        camera_timeout_s: 1.0,
        truth_tolerance_s: 0.1,
        duration_s: Some(seconds),
        out_dir: dir.join("report"),
        progress: false,
    };
    let report = runtime::fly::run(&opts, &Arc::new(AtomicBool::new(false)));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let emulated = emulator.join();
    let _ = std::fs::remove_dir_all(&dir);
    emulated
        .map_err(|_| anyhow::anyhow!("emulator thread panicked"))?
        .context("gondola emulator")?;
    report
}

/// Median and p99 pose-to-wire latency, µs.
pub fn pose_latency_us(n: usize) -> anyhow::Result<(f64, f64)> {
    let sock = UdpSocket::bind("127.0.0.1:0").context("binding the receiver")?;
    sock.set_read_timeout(Some(Duration::from_secs(1)))
        .context("socket timeout")?;
    let addr = sock.local_addr().context("receiver address")?;
    let spec = format!("udpout:{addr}")
        .parse()
        .map_err(anyhow::Error::msg)?;
    let mut gcs = GcsLinks::open(&[spec], 1, 1)?;
    let mut vehicle = Vehicle::new(VehicleConfig::default(), Settings::default());
    let mut buf = [0u8; 2048];
    let mut lat = Vec::with_capacity(n);
    let mut now = Duration::ZERO;
    let dt = Duration::from_secs_f64(1.0 / 30.0);
    let _ = PathBuf::new();
    for i in 0..n {
        now += dt;
        let mut input = StepInput::default();
        input.pose.position_ned_m = [0.001 * i as f64, 0.0, -1.8];
        let t0 = Instant::now();
        vehicle.step(now, &input);
        gcs.flush_vehicle(&mut vehicle);
        // Read until this step's LOCAL_POSITION_NED.
        let mut dec = FrameDecoder::new();
        'recv: loop {
            let len = sock.recv(&mut buf).context("receiving telemetry")?;
            dec.push(&buf[..len]);
            while let Some(f) = dec.next_frame() {
                if let Ok((_, MavMessage::LOCAL_POSITION_NED(_))) = f.decode() {
                    lat.push(t0.elapsed().as_secs_f64() * 1e6);
                    break 'recv;
                }
            }
        }
        // Drain whatever else this step sent.
        sock.set_nonblocking(true).ok();
        while sock.recv(&mut buf).is_ok() {}
        sock.set_nonblocking(false).ok();
    }
    let mut a = lat.clone();
    let mut b = lat;
    Ok((median(&mut a), percentile(&mut b, 0.99)))
}

/// Options of a benchmark's serving bridge: default config, truth localization, on the floor
/// at the origin; `udpin:127.0.0.1:0` if `udpin`, else no endpoint.
fn truth_serve(
    seed: u64,
    speed: Speed,
    udpin: bool,
    state_dir: Option<std::path::PathBuf>,
) -> anyhow::Result<SitlOptions> {
    let mavlink = if udpin {
        vec!["udpin:127.0.0.1:0".parse().map_err(anyhow::Error::msg)?]
    } else {
        Vec::new()
    };
    Ok(SitlOptions {
        speed,
        mavlink,
        state_dir,
        ..SitlOptions::offline(
            Config::default(),
            seed,
            runtime::localization::LocalizationMode::Truth,
        )
    })
}

/// A `blimp serve`-like bridge on `udpin:127.0.0.1:0` in a thread, at real time.
/// Returns its port, the stop flag and the thread.
fn serve_in_thread() -> anyhow::Result<(
    u16,
    Arc<AtomicBool>,
    std::thread::JoinHandle<anyhow::Result<()>>,
)> {
    let stop = Arc::new(AtomicBool::new(false));
    let (tx, rx) = std::sync::mpsc::channel();
    let s = stop.clone();
    let handle = std::thread::spawn(move || -> anyhow::Result<()> {
        let opts = truth_serve(1, Speed::Factor(1.0), true, None)?;
        let mut sitl = runtime::sitl::Sitl::new(&opts)?;
        let port = sitl.gcs().endpoints()[0]
            .local_addr()
            .map(|a| a.port())
            .unwrap_or(0);
        let _ = tx.send(port);
        let pacer = runtime::sitl::Pacer::new(opts.speed, sitl.now());
        while !s.load(std::sync::atomic::Ordering::Relaxed) {
            sitl.tick();
            sitl.events.clear();
            let now = sitl.now();
            pacer.wait(now, &s, || sitl.service_gcs());
        }
        Ok(())
    });
    let port = rx
        .recv_timeout(Duration::from_secs(10))
        .context("bridge did not start")?;
    Ok((port, stop, handle))
}

/// A minimal GCS for the benchmarks: an endpoint to the bridge and a receive helper.
struct Gcs {
    end: link::endpoint::Endpoint,
    frames: Vec<link::frame::RawFrame>,
    seq: u8,
}

impl Gcs {
    fn connect(port: u16) -> anyhow::Result<Self> {
        let spec = format!("udpout:127.0.0.1:{port}")
            .parse()
            .map_err(anyhow::Error::msg)?;
        Ok(Self {
            end: link::endpoint::Endpoint::open(&spec)?,
            frames: Vec::new(),
            seq: 0,
        })
    }

    /// Sends a GCS heartbeat and waits for the vehicle's: `udpin` answers peers it has heard.
    fn hello(&mut self) -> anyhow::Result<()> {
        use mavlink::dialects::common::*;
        self.send(&MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }))?;
        self.wait(Duration::from_secs(5), |m| {
            matches!(m, MavMessage::HEARTBEAT(_)).then_some(())
        })
    }

    fn send(&mut self, msg: &MavMessage) -> anyhow::Result<()> {
        let h = mavlink::MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        self.end.send(&link::frame::encode(h, msg))?;
        Ok(())
    }

    /// Waits up to `timeout` for a message `pick` accepts.
    fn wait<T>(
        &mut self,
        timeout: Duration,
        mut pick: impl FnMut(&MavMessage) -> Option<T>,
    ) -> anyhow::Result<T> {
        let deadline = Instant::now() + timeout;
        loop {
            self.frames.clear();
            self.end.poll_recv(&mut self.frames)?;
            for f in std::mem::take(&mut self.frames) {
                if let Ok((_, m)) = f.decode()
                    && let Some(v) = pick(&m)
                {
                    return Ok(v);
                }
            }
            anyhow::ensure!(Instant::now() < deadline, "timed out");
            std::thread::sleep(Duration::from_micros(50));
        }
    }
}

/// Upload then download of an `n`-item mission over loopback UDP: (upload ms, download ms).
pub fn mission_transfer_ms(n: u16) -> anyhow::Result<(f64, f64)> {
    use mavlink::dialects::common::*;
    let (port, stop, handle) = serve_in_thread()?;
    let mut gcs = Gcs::connect(port)?;
    gcs.hello()?;
    let item = |seq: u16| MISSION_ITEM_INT_DATA {
        param1: 0.0,
        param2: 0.25,
        param3: 0.0,
        param4: f32::NAN,
        x: i32::from(seq % 20) * 1000,
        y: i32::from(seq / 20) * 1000,
        z: -1.5,
        seq,
        command: MavCmd::MAV_CMD_NAV_WAYPOINT,
        target_system: 1,
        target_component: 1,
        frame: MavFrame::MAV_FRAME_LOCAL_NED,
        current: u8::from(seq == 0),
        autocontinue: 1,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
    };
    let t0 = Instant::now();
    gcs.send(&MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: n,
        target_system: 1,
        target_component: 1,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        opaque_id: 0,
    }))?;
    loop {
        let next = gcs.wait(Duration::from_secs(5), |m| match m {
            MavMessage::MISSION_REQUEST_INT(r) => Some(Some(r.seq)),
            MavMessage::MISSION_ACK(a) => {
                Some((a.mavtype != MavMissionResult::MAV_MISSION_ACCEPTED).then_some(u16::MAX))
            }
            _ => None,
        })?;
        match next {
            Some(u16::MAX) => anyhow::bail!("upload refused"),
            Some(seq) => gcs.send(&MavMessage::MISSION_ITEM_INT(item(seq)))?,
            None => break,
        }
    }
    let upload = t0.elapsed().as_secs_f64() * 1000.0;
    let t1 = Instant::now();
    gcs.send(&MavMessage::MISSION_REQUEST_LIST(
        MISSION_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        },
    ))?;
    let count = gcs.wait(Duration::from_secs(5), |m| match m {
        MavMessage::MISSION_COUNT(c) => Some(c.count),
        _ => None,
    })?;
    anyhow::ensure!(count == n, "downloaded count {count} != {n}");
    for seq in 0..n {
        gcs.send(&MavMessage::MISSION_REQUEST_INT(MISSION_REQUEST_INT_DATA {
            seq,
            target_system: 1,
            target_component: 1,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        }))?;
        let got = gcs.wait(Duration::from_secs(5), |m| match m {
            MavMessage::MISSION_ITEM_INT(i) if i.seq == seq => Some(i.clone()),
            _ => None,
        })?;
        anyhow::ensure!(
            got.x == item(seq).x && got.y == item(seq).y,
            "item {seq} differs"
        );
    }
    gcs.send(&MavMessage::MISSION_ACK(MISSION_ACK_DATA {
        target_system: 1,
        target_component: 1,
        mavtype: MavMissionResult::MAV_MISSION_ACCEPTED,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        opaque_id: 0,
    }))?;
    let download = t1.elapsed().as_secs_f64() * 1000.0;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    handle
        .join()
        .map_err(|_| anyhow::anyhow!("bridge thread panicked"))??;
    Ok((upload, download))
}

/// Sends `rate` PARAM_REQUEST_READ per second for `secs` seconds; returns (messages in per s,
/// PARAM_VALUE answers out per s, LOCAL_POSITION_NED per s received meanwhile).
pub fn throughput(rate: u32, secs: f64) -> anyhow::Result<(f64, f64, f64)> {
    use mavlink::dialects::common::*;
    let (port, stop, handle) = serve_in_thread()?;
    let mut gcs = Gcs::connect(port)?;
    gcs.hello()?;
    let start = Instant::now();
    let (mut sent, mut answers, mut poses) = (0u64, 0u64, 0u64);
    let per_ms = f64::from(rate) / 1000.0;
    let mut frames = Vec::new();
    while start.elapsed().as_secs_f64() < secs {
        let due = (start.elapsed().as_secs_f64() * 1000.0 * per_ms) as u64;
        while sent < due {
            gcs.send(&MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                param_index: (sent % 20) as i16,
                target_system: 1,
                target_component: 1,
                param_id: "".into(),
            }))?;
            sent += 1;
        }
        frames.clear();
        gcs.end.poll_recv(&mut frames)?;
        for f in &frames {
            match f.message_id {
                22 => answers += 1,
                32 => poses += 1,
                _ => {}
            }
        }
        std::thread::sleep(Duration::from_micros(100));
    }
    // Collect stragglers for 100 ms.
    let tail = Instant::now();
    while tail.elapsed() < Duration::from_millis(100) {
        frames.clear();
        gcs.end.poll_recv(&mut frames)?;
        answers += frames.iter().filter(|f| f.message_id == 22).count() as u64;
        std::thread::sleep(Duration::from_micros(100));
    }
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    handle
        .join()
        .map_err(|_| anyhow::anyhow!("bridge thread panicked"))??;
    Ok((
        sent as f64 / secs,
        answers as f64 / secs,
        poses as f64 / secs,
    ))
}
