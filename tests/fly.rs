//! `blimp fly` against the gondola emulator on a pseudo-terminal and a replayed camera folder:
//! from the bridge's side nothing is simulated. A ground station on UDP arms it; a
//! motion-capture sender on UDP gives the truth.

use std::net::UdpSocket;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use link::frame::{FrameDecoder, encode};
use mavlink::dialects::common::*;
use runtime::bridge::BridgeOptions;
use runtime::fly::{FlyOptions, FlyReport};
use sim::render::{CameraModel, Room, SceneVariation, render};

#[path = "../runtime/tests/support/fly_scene.rs"]
mod fly_scene;
use fly_scene::{GCS, Heard, POSE, arm, bridge_udp_ports, gcs_heartbeat, mocap};

/// A socket on any free port, for a test's own sender (ground station, motion capture).
fn any_port_socket() -> UdpSocket {
    UdpSocket::bind("127.0.0.1:0").expect("bind")
}

/// `n` PNG frames of `w` x `h` seen from [`POSE`] in the default room.
fn camera_folder(dir: &Path, n: usize, w: u32, h: u32) -> PathBuf {
    let out = dir.join(format!("frames-{w}x{h}-{n}"));
    std::fs::create_dir_all(&out).expect("mkdir");
    let room = Room::default();
    let img = render(
        &room,
        &SceneVariation::default(),
        &POSE,
        &CameraModel::with_size(w, h),
    );
    for i in 0..n {
        img.save(out.join(format!("{i:05}.png"))).expect("png");
    }
    out
}

/// The emulator on the master side of a pty; the bridge opens the slave as `serial:`.
struct PtyGondola {
    spec: link::endpoint::EndpointSpec,
    stop: Arc<AtomicBool>,
    emulator: Option<std::thread::JoinHandle<anyhow::Result<()>>>,
    // Kept open for the bridge (a pty without an open master is a hang-up).
    _master: Option<std::os::fd::OwnedFd>,
    _slave: std::os::fd::OwnedFd,
}

impl PtyGondola {
    fn start(with_emulator: bool) -> Self {
        let pty = nix::pty::openpty(None, None).expect("openpty");
        let slave_path = nix::unistd::ttyname(&pty.slave).expect("ttyname");
        let mut t = nix::sys::termios::tcgetattr(&pty.slave).expect("tcgetattr");
        nix::sys::termios::cfmakeraw(&mut t);
        nix::sys::termios::tcsetattr(&pty.slave, nix::sys::termios::SetArg::TCSANOW, &t)
            .expect("tcsetattr");
        let spec = format!("serial:{}:115200", slave_path.display())
            .parse()
            .expect("spec");
        let stop = Arc::new(AtomicBool::new(false));
        let (emulator, master) = if with_emulator {
            let flags = nix::fcntl::fcntl(pty.master.as_raw_fd(), nix::fcntl::FcntlArg::F_GETFL)
                .expect("getfl");
            nix::fcntl::fcntl(
                pty.master.as_raw_fd(),
                nix::fcntl::FcntlArg::F_SETFL(
                    nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK,
                ),
            )
            .expect("nonblock");
            let file = std::fs::File::from(pty.master);
            let s = stop.clone();
            let handle = std::thread::spawn(move || {
                runtime::emulator::run_stream(
                    file,
                    sim::SimConfig::default(),
                    3,
                    &s,
                    Duration::from_millis(2),
                    None,
                )
            });
            (Some(handle), None)
        } else {
            (None, Some(pty.master))
        };
        Self {
            spec,
            stop,
            emulator,
            _master: master,
            _slave: pty.slave,
        }
    }
}

impl Drop for PtyGondola {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(h) = self.emulator.take() {
            h.join().expect("join").expect("emulator");
        }
    }
}

fn options(
    gondola: &PtyGondola,
    camera: &Path,
    gcs_port: u16,
    truth_port: Option<u16>,
    duration_s: f64,
    out: &Path,
) -> FlyOptions {
    FlyOptions {
        bridge: BridgeOptions {
            mavlink: vec![format!("udpin:127.0.0.1:{gcs_port}").parse().expect("gcs")],
            ..BridgeOptions::new(runtime::config::Config::default())
        },
        gondola: gondola.spec.clone(),
        camera: format!("dir:{}", camera.display()).parse().expect("camera"),
        model: runtime::cnn::default_model_path(),
        truth: truth_port.map(|p| format!("udpin:127.0.0.1:{p}").parse().expect("truth")),
        camera_timeout_s: 1.0,
        truth_tolerance_s: 0.1,
        duration_s: Some(duration_s),
        out_dir: out.to_path_buf(),
        progress: false,
    }
}

fn fly_in_background(opts: FlyOptions) -> std::thread::JoinHandle<anyhow::Result<FlyReport>> {
    std::thread::spawn(move || runtime::fly::run(&opts, &Arc::new(AtomicBool::new(false))))
}

/// A ground station on `sock` talking to the bridge on `port`: heartbeats at 2 Hz, an ARM command
/// at `arm_at`, listening until `until`.
fn ground_station(
    sock: &UdpSocket,
    port: u16,
    arm_at: Duration,
    until: Duration,
) -> Heard<Duration> {
    sock.set_read_timeout(Some(Duration::from_millis(20)))
        .expect("timeout");
    let to = format!("127.0.0.1:{port}");
    let start = Instant::now();
    let mut next_hb = Duration::ZERO;
    let mut armed_sent = false;
    let mut dec = FrameDecoder::new();
    let mut buf = [0u8; 4096];
    let mut heard = Heard::default();
    while start.elapsed() < until {
        let t = start.elapsed();
        if t >= next_hb {
            let _ = sock.send_to(&encode(GCS, &gcs_heartbeat()), &to);
            next_hb += Duration::from_millis(500);
        }
        if t >= arm_at && !armed_sent {
            armed_sent = true;
            let _ = sock.send_to(&encode(GCS, &arm()), &to);
        }
        if let Ok(n) = sock.recv(&mut buf) {
            dec.push(&buf[..n]);
        }
        while let Some(f) = dec.next_frame() {
            if let Ok((_, msg)) = f.decode() {
                heard.hear(t, msg);
            }
        }
    }
    heard
}

/// A motion-capture system sending [`POSE`] as ATT_POS_MOCAP from `sock` to `port` at 50 Hz
/// until `stop`.
fn motion_capture(
    sock: UdpSocket,
    port: u16,
    stop: Arc<AtomicBool>,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || {
        let msg = mocap();
        while !stop.load(Ordering::Relaxed) {
            let _ = sock.send_to(&encode(GCS, &msg), ("127.0.0.1", port));
            std::thread::sleep(Duration::from_millis(20));
        }
    })
}

#[test]
fn fly_arms_localizes_and_reports_live_error_against_motion_capture() {
    let tmp = tempfile::tempdir().expect("tmp");
    let gondola = PtyGondola::start(true);
    let frames = camera_folder(tmp.path(), 180, 128, 128);
    let (gcs_sock, mocap_sock) = (any_port_socket(), any_port_socket());
    let [gcs_port, truth_port] = bridge_udp_ports();
    let out = tmp.path().join("report");
    let fly = fly_in_background(options(
        &gondola,
        &frames,
        gcs_port,
        Some(truth_port),
        5.0,
        &out,
    ));
    let mocap_stop = Arc::new(AtomicBool::new(false));
    let mocap = motion_capture(mocap_sock, truth_port, mocap_stop.clone());
    let heard = ground_station(
        &gcs_sock,
        gcs_port,
        Duration::from_millis(2000),
        Duration::from_millis(4500),
    );
    mocap_stop.store(true, Ordering::Relaxed);
    mocap.join().expect("mocap");
    let report = fly.join().expect("join").expect("fly");

    assert_eq!(
        heard.arm_result.map(|(_, r)| r),
        Some(MavResult::MAV_RESULT_ACCEPTED),
        "pre-flight checks should pass: {}",
        heard.texts
    );
    // The published pose is the CNN's view of the replayed frames.
    let last = heard.local_positions.last().expect("LOCAL_POSITION_NED");
    let err = (f64::from(last[0]) - POSE.position_ned_m[0])
        .hypot(f64::from(last[1]) - POSE.position_ned_m[1]);
    assert!(err < 0.5, "published {last:?}, frames from {POSE:?}");
    assert!(
        heard.latency_ms.last().is_some_and(|&ms| ms >= 0.0),
        "{heard:?}"
    );
    // 30 Hz replay for ~5 s.
    assert!(report.frames >= 100, "{report:?}");
    assert!(
        report.fixes >= 100 && report.misfit_frames == 0,
        "{report:?}"
    );
    assert!(report.latency_ms.n >= 100 && report.latency_ms.median >= 0.0);
    assert!(report.armed_s > 1.0, "{report:?}");
    let t = report.table_ii.expect("table II with --truth");
    assert!(t.horizontal_m.n > 30, "{t:?}");
    assert!(t.horizontal_m.mean < 0.5, "{t:?}");
    assert!(t.heading_deg.mean < 20.0, "{t:?}");
    for f in ["fly-report.md", "fly-report.json", "fly-truth.csv"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
}

#[test]
fn fly_refuses_to_arm_with_the_reason() {
    let tmp = tempfile::tempdir().expect("tmp");
    let empty = tmp.path().join("empty");
    std::fs::create_dir_all(&empty).expect("mkdir");
    let good = camera_folder(tmp.path(), 90, 128, 128);
    let wide = camera_folder(tmp.path(), 90, 96, 64);
    let cases: [(&Path, bool, &str); 3] = [
        (&empty, true, "no camera frames"),
        (&wide, true, "camera 96x64 but model for 128x128"),
        (&good, false, "gondola silent"),
    ];
    let sockets: [UdpSocket; 3] = std::array::from_fn(|_| any_port_socket());
    let ports: [u16; 3] = bridge_udp_ports();
    let runs: Vec<_> = cases
        .into_iter()
        .zip(ports)
        .enumerate()
        .map(|(i, ((camera, with_emulator, reason), port))| {
            let gondola = PtyGondola::start(with_emulator);
            let out = tmp.path().join(format!("out{i}"));
            let fly = fly_in_background(options(&gondola, camera, port, None, 3.0, &out));
            (gondola, port, fly, reason)
        })
        .collect();
    let listeners: Vec<_> = runs
        .iter()
        .zip(sockets)
        .map(|((_, port, _, _), sock)| {
            let port = *port;
            std::thread::spawn(move || {
                ground_station(
                    &sock,
                    port,
                    Duration::from_millis(1500),
                    Duration::from_millis(2500),
                )
            })
        })
        .collect();
    for ((gondola, _, fly, reason), listener) in runs.into_iter().zip(listeners) {
        let heard = listener.join().expect("gcs");
        let report = fly.join().expect("join").expect("fly");
        drop(gondola);
        assert_eq!(
            heard.arm_result.map(|(_, r)| r),
            Some(MavResult::MAV_RESULT_DENIED),
            "{reason}: {heard:?}"
        );
        assert!(
            heard.texts.replace('\n', "").contains(reason),
            "expected {reason:?} in {:?}",
            heard.texts
        );
        assert_eq!(report.armed_s, 0.0);
    }
}

#[test]
fn fly_stops_before_starting_on_a_missing_model_or_device() {
    let tmp = tempfile::tempdir().expect("tmp");
    let frames = camera_folder(tmp.path(), 3, 128, 128);
    let run = |args: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_blimp"))
            .arg("fly")
            .args(args)
            .args(["--no-zenoh", "--duration", "1", "--quiet"])
            .arg("--out")
            .arg(tmp.path().join("out"))
            .arg("--state-dir")
            .arg(tmp.path().join("state"))
            .output()
            .expect("run blimp");
        (
            out.status.code(),
            String::from_utf8_lossy(&out.stderr).to_string(),
        )
    };
    let camera = format!("dir:{}", frames.display());
    let missing_model = tmp.path().join("nope.safetensors");
    let (code, err) = run(&[
        "--gondola",
        "udpin:127.0.0.1:0",
        "--camera",
        &camera,
        "--model",
        missing_model.to_str().expect("utf8"),
    ]);
    assert_ne!(code, Some(0));
    assert!(err.contains("nope.safetensors"), "{err}");
    let (code, err) = run(&[
        "--gondola",
        "serial:/dev/ttyUSB-not-here:115200",
        "--camera",
        &camera,
    ]);
    assert_ne!(code, Some(0));
    assert!(err.contains("ttyUSB-not-here"), "{err}");
    let (code, err) = run(&[
        "--gondola",
        "udpin:127.0.0.1:0",
        "--camera",
        "v4l2:/dev/video-not-here",
    ]);
    assert_ne!(code, Some(0));
    assert!(err.contains("cannot open"), "{err}");
    let (code, err) = run(&["--gondola", "udpin:127.0.0.1:0", "--camera", "sim"]);
    assert_ne!(code, Some(0));
    assert!(err.contains("camera sim"), "{err}");
}
