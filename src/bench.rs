//! `blimp bench`: the performance figures of BENCHMARKS.md, measured on this machine.
//!
//! - `control`: one control step (estimator update + autopilot: PIDs, navigator, mixer), ns.
//! - `sim`: the paper's experiment with truth localization and no MAVLink, at maximum speed on
//!   one thread: simulated seconds per wall-clock second.
//! - `pose-latency`: pose handed to the vehicle -> LOCAL_POSITION_NED datagram received by a
//!   UDP socket on loopback, µs.
//!
//! Each figure is the median of `--runs` runs (the machine is noisy); the spread is printed too.

use std::net::UdpSocket;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use std::time::{Duration, Instant};

use anyhow::Context;
use autopilot::{Autopilot, AutopilotConfig, Estimator, EstimatorConfig, Fix, Step};
use link::frame::FrameDecoder;
use link::router::GcsLinks;
use link::vehicle::params::Settings;
use link::vehicle::{StepInput, Vehicle, VehicleConfig};
use mavlink::dialects::common::MavMessage;

use crate::config::Config;
use crate::experiment::{ExperimentOptions, square_corners};
use crate::sitl::{SitlOptions, Speed};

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
            factors.push(sim_speed(i as u64 + 1)?);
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
        Fix {
            xy_m: Some([0.0, 0.0]),
            yaw_rad: Some(0.0),
            height_m: Some(1.8),
        },
    );
    ap.arm(&est.estimate(now));
    let _ = ap.start_mission(None);
    let start = Instant::now();
    for _ in 0..n {
        now += dt;
        est.update(
            now,
            Fix {
                xy_m: Some([pos[0], pos[1]]),
                yaw_rad: Some(yaw),
                height_m: Some(-pos[2]),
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
pub fn sim_speed(seed: u64) -> anyhow::Result<f64> {
    let dir = std::env::temp_dir().join(format!("blimp-bench-{}", std::process::id()));
    let opts = ExperimentOptions {
        sitl: SitlOptions {
            config: Config::default(),
            seed,
            speed: Speed::Max,
            mavlink: Vec::new(),
            tlog: None,
            state_dir: None,
            start: (0.0, 0.0, 0.0),
            plan: None,
        },
        laps: 1,
        out_dir: dir.clone(),
        max_sim_time_s: 300.0,
        progress: false,
    };
    let stop = Arc::new(AtomicBool::new(false));
    let start = Instant::now();
    let report = crate::experiment::run(&opts, &stop)?;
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
        gcs.flush_vehicle(&mut vehicle)?;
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
