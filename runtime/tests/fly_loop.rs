//! `blimp fly`'s loop on virtual time: the same scheduler [`runtime::fly::run`] drives on the
//! wall clock, fed here by hand, so five seconds of flight take milliseconds and every time in
//! it is exact. The gondola is the simulator's microcontroller speaking MAVLink bytes, the
//! camera frames go through the real CNN step ([`runtime::cnn::fix_frame`]), the ground station
//! talks over real UDP, the motion capture is ATT_POS_MOCAP. The checks are those of the
//! real-time test (`tests/fly.rs`), plus what only a virtual clock can pin down.

use std::net::UdpSocket;
use std::time::Duration;

use link::frame::{FrameDecoder, RawFrame, encode};
use mavlink::dialects::common::*;
use runtime::bridge::{Bridge, BridgeOptions};
use runtime::camera::{Frame, GlitchStats, WorkerMsg};
use runtime::cnn::{FrameFix, fix_frame, model_px};
use runtime::flight_log::{FlightLog, Keep};
use runtime::fly::{FlyLoop, FlyReport, LoopSettings, Now};
use sim::render::{CameraModel, Room, SceneVariation, render};

mod support;
use support::fly_scene::{GCS, Heard, POSE, arm, bridge_udp_ports, gcs_heartbeat, mocap};

/// The virtual wall clock at the loop's start (any Unix time after 2015, for signing).
const UNIX_START: Duration = Duration::from_secs(1_800_000_000);

/// The virtual CNN: each fix is ready this long after its frame.
const CNN_TIME: Duration = Duration::from_millis(4);

/// What the virtual run had: a camera (frame size) or none, a gondola or a silent one.
struct Scenario {
    camera_px: Option<[u32; 2]>,
    gondola: bool,
    truth: bool,
    arm_at: Duration,
    until: Duration,
}

/// Control steps taken, and when.
#[derive(Default, Debug)]
struct Steps {
    at: Vec<Duration>,
}

fn run(s: &Scenario) -> (Heard<Duration>, FlyReport, Steps) {
    let net = runtime::cnn::load_model(&runtime::cnn::default_model_path()).expect("model");
    let px = model_px(&net);
    let gcs = UdpSocket::bind("127.0.0.1:0").expect("bind");
    gcs.set_nonblocking(true).expect("nonblocking");
    let [port] = bridge_udp_ports();
    let bridge = Bridge::new(&BridgeOptions {
        mavlink: vec![format!("udpin:127.0.0.1:{port}").parse().expect("spec")],
        ..BridgeOptions::new(runtime::config::Config::default())
    })
    .expect("bridge");
    let mut fly = FlyLoop::new(
        bridge,
        LoopSettings {
            model_px: px,
            camera_timeout_s: 1.0,
            truth_tolerance_s: 0.1,
            with_truth: s.truth,
            progress: false,
            camera: "virtual".into(),
        },
        FlightLog::new(None, Keep::Report).expect("log"),
        None,
    );
    let mut gondola = s.gondola.then(|| {
        sim::SimulatedBlimp::new(
            sim::SimConfig::default(),
            3,
            sim::BlimpState::on_floor(0.0, 0.0, 0.0),
        )
    });
    let image = s.camera_px.map(|[w, h]| {
        render(
            &Room::default(),
            &SceneVariation::default(),
            &POSE,
            &CameraModel::with_size(w, h),
        )
    });
    let mocap = mocap();

    let to = format!("127.0.0.1:{port}");
    let frame_period = Duration::from_secs(1) / 30;
    let mut next_frame = Duration::ZERO;
    let mut in_cnn: std::collections::VecDeque<(Duration, FrameFix)> = Default::default();
    let mut gondola_frames: Vec<RawFrame> = Vec::new();
    let mut gondola_rx = FrameDecoder::new();
    let mut command_rx = FrameDecoder::new();
    let mut gcs_rx = FrameDecoder::new();
    let mut heard = Heard::default();
    let mut steps = Steps::default();
    let mut armed_sent = false;
    let mut buf = [0u8; 65536];
    let tick = Duration::from_millis(1);
    let mut t = Duration::ZERO;
    while t < s.until {
        let now = Now {
            since_start: t,
            unix: UNIX_START + t,
        };
        // The camera: a frame every 1/30 s, its fix out of the CNN CNN_TIME later.
        if let Some(img) = &image
            && t >= next_frame
        {
            next_frame += frame_period;
            let frame = Frame {
                timestamp_s: now.unix.as_secs_f64(),
                image: img.clone(),
                known_glitch: None,
            };
            let ready = t + CNN_TIME;
            let fix = fix_frame(&net, px, &frame, || (UNIX_START + ready).as_secs_f64());
            in_cnn.push_back((ready, fix));
        }
        while in_cnn.front().is_some_and(|(ready, _)| *ready <= t) {
            if let Some((_, item)) = in_cnn.pop_front() {
                let glitches = GlitchStats::default();
                fly.on_camera(now, WorkerMsg::Frame { item, glitches });
            }
        }
        // The motion capture at 50 Hz.
        if s.truth && t.as_millis().is_multiple_of(20) {
            fly.on_truth(now, &mocap);
        }
        // The ground station: heartbeats at 2 Hz, one ARM.
        if t.as_millis().is_multiple_of(500) {
            gcs.send_to(&encode(GCS, &gcs_heartbeat()), &to)
                .expect("send");
        }
        if t >= s.arm_at && !armed_sent {
            armed_sent = true;
            gcs.send_to(&encode(GCS, &arm()), &to).expect("send");
        }
        // The gondola's microcontroller, one millisecond of physics.
        if let Some(g) = &mut gondola {
            g.step(tick);
            while let Some((h, m)) = g.poll_transmit() {
                gondola_rx.push(&encode(h, &m));
            }
            while let Some(f) = gondola_rx.next_frame() {
                gondola_frames.push(f);
            }
        }
        // The loop: a step when one is due, the ground stations otherwise.
        if fly.step_due(t) {
            steps.at.push(t);
            let command = fly.step(now, &gondola_frames).expect("unsigned command");
            gondola_frames.clear();
            if let Some(g) = &mut gondola {
                command_rx.push(&command);
                while let Some(f) = command_rx.next_frame() {
                    let (h, m) = f.decode().expect("command decodes");
                    g.handle_message(&h, &m);
                }
            }
        } else {
            fly.service_gcs(t);
        }
        while let Ok(n) = gcs.recv(&mut buf) {
            gcs_rx.push(&buf[..n]);
        }
        while let Some(f) = gcs_rx.next_frame() {
            if let Ok((_, msg)) = f.decode() {
                heard.hear(t, msg);
            }
        }
        t += tick;
    }
    let report = fly
        .finish(Now {
            since_start: t,
            unix: UNIX_START + t,
        })
        .expect("finish");
    (heard, report, steps)
}

#[test]
fn fly_loop_arms_localizes_and_reports_live_error_on_virtual_time() {
    let started = std::time::Instant::now();
    let (heard, report, steps) = run(&Scenario {
        camera_px: Some([128, 128]),
        gondola: true,
        truth: true,
        arm_at: Duration::from_millis(2000),
        until: Duration::from_millis(5000),
    });
    let (acked_at, result) = heard.arm_result.expect("an ARM answer");
    assert_eq!(
        result,
        MavResult::MAV_RESULT_ACCEPTED,
        "pre-flight checks should pass: {}",
        heard.texts
    );
    // Answered in the same millisecond it arrived: the loop serves the GCS between steps.
    assert!(
        acked_at <= Duration::from_millis(2001),
        "ARM answered at {acked_at:?}"
    );
    // The published pose is the CNN's view of the frames.
    let last = heard.local_positions.last().expect("LOCAL_POSITION_NED");
    let err = (f64::from(last[0]) - POSE.position_ned_m[0])
        .hypot(f64::from(last[1]) - POSE.position_ned_m[1]);
    assert!(err < 0.5, "published {last:?}, frames from {POSE:?}");
    // Frame capture to pose flown: the CNN's 4 ms plus at most the wait for the half-period
    // gate of the schedule (one step per half period), never more than a camera period.
    let lat = report.latency_ms;
    assert!(
        lat.n >= 140 && lat.median >= 4.0 - 1e-3 && lat.p99 <= 1e3 / 30.0,
        "{lat:?}"
    );
    assert!(
        heard
            .latency_ms
            .iter()
            .all(|&ms| (3.99..=34.0).contains(&ms)),
        "LOC_LAT_MS {:?}",
        heard.latency_ms
    );
    // 30 Hz camera for 5 s: every frame arrives and gives a fix.
    assert_eq!(report.frames, 150, "{report:?}");
    assert_eq!(report.fixes, 150, "{report:?}");
    assert_eq!(report.misfit_frames + report.unusable_frames, 0);
    // Frame-driven: one step per fix, plus the first (before any frame). Never two steps closer
    // than half a period, never a gap longer than the 1.5-period fallback.
    assert_eq!(steps.at.len(), 151, "steps at {:?}", steps.at);
    for w in steps.at.windows(2) {
        let gap = w[1] - w[0];
        assert!(
            gap >= Duration::from_secs(1) / 60 && gap <= Duration::from_secs(1) / 20,
            "steps {:?} -> {:?}",
            w[0],
            w[1]
        );
    }
    // Armed from 2.0 s to the end: 3 s of 30 Hz steps.
    assert!(
        (report.armed_s - 3.0).abs() < 0.1,
        "armed {} s",
        report.armed_s
    );
    let t = report.table_ii.expect("table II with the motion capture");
    assert!(t.horizontal_m.n > 80, "{t:?}");
    assert!(t.horizontal_m.mean < 0.5, "{t:?}");
    assert!(t.heading_deg.mean < 20.0, "{t:?}");
    assert_eq!(report.truth_unpaired, 0, "{report:?}");
    // Five seconds of flight, 150 CNN runs included, in well under the five seconds.
    assert!(
        started.elapsed() < Duration::from_secs(5),
        "took {:?}",
        started.elapsed()
    );
}

#[test]
fn fly_loop_refuses_to_arm_with_the_reason_on_virtual_time() {
    let cases: [(Option<[u32; 2]>, bool, &str); 3] = [
        (None, true, "no camera frames"),
        (Some([96, 64]), true, "camera 96x64 but model for 128x128"),
        (Some([128, 128]), false, "gondola silent"),
    ];
    for (camera_px, gondola, reason) in cases {
        let (heard, report, _) = run(&Scenario {
            camera_px,
            gondola,
            truth: false,
            arm_at: Duration::from_millis(1500),
            until: Duration::from_millis(2000),
        });
        let (_, result) = heard.arm_result.expect("an ARM answer");
        assert_eq!(result, MavResult::MAV_RESULT_DENIED, "{reason}: {heard:?}");
        assert!(
            heard.texts.replace('\n', "").contains(reason),
            "expected {reason:?} in {:?}",
            heard.texts
        );
        assert_eq!(report.armed_s, 0.0);
        assert!(report.table_ii.is_none());
    }
}
