//! `blimp bench robustness`: the control loop under attack. A `blimp serve` bridge runs
//! in real time on `udpin:127.0.0.1:0` in a thread; a real ground station (heartbeats from its
//! own socket) receives the pose stream while attackers on other sockets flood the same port.
//! For each attack: the worst and 99th-percentile lateness of a control step against its
//! schedule (plus the step's own time), and the worst and p99 gap of LOCAL_POSITION_NED at the
//! ground station. Then the memory a long serve grows by per simulated hour.

use std::net::UdpSocket;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use rand::{Rng, SeedableRng};

use runtime::sitl::{CONTROL_RATE_HZ, Sitl, Speed};

/// One attack's figures.
#[derive(Clone, Debug)]
pub struct AttackFigures {
    /// The attack.
    pub name: &'static str,
    /// Control steps run while it lasted.
    pub steps: usize,
    /// Worst lateness of a control step (start against schedule, plus its own run time), ms.
    pub worst_step_ms: f64,
    /// 99th percentile of the same, ms.
    pub p99_step_ms: f64,
    /// Worst gap between two LOCAL_POSITION_NED at the ground station, ms.
    pub worst_pose_gap_ms: f64,
    /// 99th percentile of the same, ms.
    pub p99_pose_gap_ms: f64,
}

/// The attacks, by name.
pub const ATTACKS: [&str; 7] = [
    "none",
    "param-list datagram",
    "param-set burst",
    "300 source ports",
    "garbage bytes",
    "mission count 65535",
    "random valid frames",
];

fn frame(sys: u8, msg: &MavMessage) -> Vec<u8> {
    link::frame::encode(
        MavHeader {
            system_id: u32::from(sys),
            component_id: 190,
            sequence: 0,
        },
        msg,
    )
}

fn gcs_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// A datagram of `n` copies of `msg`, at most 64 kB.
fn datagram_of(msg: &MavMessage, max_bytes: usize) -> Vec<u8> {
    let one = frame(250, msg);
    let mut out = Vec::with_capacity(max_bytes);
    while out.len() + one.len() <= max_bytes {
        out.extend_from_slice(&one);
    }
    out
}

/// Runs one attack for `seconds` against a fresh bridge and measures it.
pub fn attack(name: &'static str, seconds: f64, seed: u64) -> anyhow::Result<AttackFigures> {
    let state = tempfile::tempdir().context("state dir")?;
    let stop = Arc::new(AtomicBool::new(false));
    let (port_tx, port_rx) = std::sync::mpsc::channel();
    let s = stop.clone();
    let state_dir = state.path().to_path_buf();
    let bridge = std::thread::spawn(move || -> anyhow::Result<Vec<f64>> {
        let opts = super::truth_serve(seed, Speed::Factor(1.0), true, Some(state_dir))?;
        let mut sitl = Sitl::new(&opts)?;
        let port = sitl.gcs().endpoints()[0]
            .local_addr()
            .map(|a| a.port())
            .unwrap_or(0);
        let _ = port_tx.send(port);
        // The serve loop of `blimp serve`, with each step's lateness recorded.
        let start_wall = Instant::now();
        let start_sim = sitl.now();
        let mut late_ms = Vec::new();
        while !s.load(Ordering::Relaxed) {
            let due = start_wall + sitl.now().saturating_sub(start_sim);
            sitl.tick();
            sitl.events.clear();
            let ended = Instant::now();
            late_ms.push((ended.saturating_duration_since(due)).as_secs_f64() * 1e3);
            let next = start_wall + sitl.now().saturating_sub(start_sim);
            while Instant::now() < next && !s.load(Ordering::Relaxed) {
                sitl.service_gcs();
                std::thread::sleep(
                    next.saturating_duration_since(Instant::now())
                        .min(Duration::from_micros(200)),
                );
            }
        }
        Ok(late_ms)
    });
    let port = port_rx
        .recv_timeout(Duration::from_secs(10))
        .context("bridge did not start")?;
    let target = format!("127.0.0.1:{port}");

    // The real ground station: heartbeats at 1 Hz, pose arrivals timed.
    let gcs = UdpSocket::bind("127.0.0.1:0")?;
    gcs.set_read_timeout(Some(Duration::from_millis(20)))?;
    gcs.send_to(&frame(255, &gcs_heartbeat()), &target)?;
    let warmup = Duration::from_secs(1);
    let total = warmup + Duration::from_secs_f64(seconds);
    let t0 = Instant::now();

    // The attacker, on its own thread and sockets.
    let attacking = Arc::new(AtomicBool::new(true));
    let a = attacking.clone();
    let target_a = target.clone();
    let attacker = std::thread::spawn(move || -> anyhow::Result<()> {
        std::thread::sleep(warmup);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let sock = UdpSocket::bind("127.0.0.1:0")?;
        let ports: Vec<UdpSocket> = if name == "300 source ports" {
            (0..300)
                .map(|_| UdpSocket::bind("127.0.0.1:0"))
                .collect::<Result<_, _>>()?
        } else {
            Vec::new()
        };
        let param_list = datagram_of(
            &MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
                target_system: 1,
                target_component: 1,
            }),
            56_000,
        );
        while a.load(Ordering::Relaxed) {
            match name {
                "param-list datagram" => {
                    let _ = sock.send_to(&param_list, &target_a);
                }
                "param-set burst" => {
                    for i in 0..3000u32 {
                        let msg = MavMessage::PARAM_SET(PARAM_SET_DATA {
                            param_value: 0.1 + (i % 100) as f32 * 0.001,
                            target_system: 1,
                            target_component: 1,
                            param_id: "DIST_KP".into(),
                            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
                        });
                        let _ = sock.send_to(&frame(250, &msg), &target_a);
                    }
                }
                "300 source ports" => {
                    let msg = MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
                        time_unix_usec: 0,
                        time_boot_ms: 0,
                    });
                    for p in &ports {
                        let _ = p.send_to(&frame(250, &msg), &target_a);
                    }
                }
                "garbage bytes" => {
                    for _ in 0..50 {
                        let n = rng.gen_range(1..1400);
                        let bytes: Vec<u8> = (0..n)
                            .map(|_| {
                                if rng.gen_bool(0.05) {
                                    0xFD
                                } else {
                                    rng.r#gen()
                                }
                            })
                            .collect();
                        let _ = sock.send_to(&bytes, &target_a);
                    }
                }
                "mission count 65535" => {
                    let msg = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
                        count: 65535,
                        target_system: 1,
                        target_component: 1,
                        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
                        opaque_id: 0,
                    });
                    for _ in 0..100 {
                        let _ = sock.send_to(&frame(250, &msg), &target_a);
                    }
                }
                "random valid frames" => {
                    for _ in 0..200 {
                        let msg = random_message(&mut rng);
                        let _ = sock.send_to(&frame(250, &msg), &target_a);
                    }
                }
                _ => {}
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        Ok(())
    });

    let mut poses: Vec<Instant> = Vec::new();
    let mut last_hb = Instant::now();
    let mut buf = [0u8; 2048];
    let mut decoder = link::frame::FrameDecoder::new();
    while t0.elapsed() < total {
        if last_hb.elapsed() >= Duration::from_secs(1) {
            gcs.send_to(&frame(255, &gcs_heartbeat()), &target)?;
            last_hb = Instant::now();
        }
        if let Ok((n, _)) = gcs.recv_from(&mut buf) {
            decoder.push(&buf[..n]);
            while let Some(f) = decoder.next_frame() {
                if f.message_id == 32 && t0.elapsed() >= warmup {
                    poses.push(Instant::now());
                }
            }
        }
    }
    attacking.store(false, Ordering::Relaxed);
    let _ = attacker.join();
    stop.store(true, Ordering::Relaxed);
    let late_ms = bridge
        .join()
        .map_err(|_| anyhow::anyhow!("bridge thread panicked"))??;
    // Only the steps during the attack (the last `seconds` of the run).
    let attack_steps = (seconds * CONTROL_RATE_HZ) as usize;
    let mut steps: Vec<f64> = late_ms.iter().rev().take(attack_steps).copied().collect();
    let mut gaps: Vec<f64> = poses
        .windows(2)
        .map(|w| (w[1] - w[0]).as_secs_f64() * 1e3)
        .collect();
    if poses.is_empty() {
        gaps.push(seconds * 1e3);
    }
    Ok(AttackFigures {
        name,
        steps: steps.len(),
        worst_step_ms: steps.iter().copied().fold(0.0, f64::max),
        p99_step_ms: super::percentile(&mut steps, 0.99),
        worst_pose_gap_ms: gaps.iter().copied().fold(0.0, f64::max),
        p99_pose_gap_ms: super::percentile(&mut gaps, 0.99),
    })
}

fn random_message(rng: &mut impl Rng) -> MavMessage {
    match rng.gen_range(0..6) {
        0 => MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: rng.gen_range(-1..100),
            target_system: 1,
            target_component: 1,
            param_id: "DIST_KP".into(),
        }),
        1 => MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: rng.r#gen(),
            param2: rng.r#gen(),
            param3: rng.r#gen(),
            param4: rng.r#gen(),
            param5: rng.r#gen(),
            param6: rng.r#gen(),
            param7: rng.r#gen(),
            command: MavCmd::MAV_CMD_REQUEST_MESSAGE,
            target_system: 1,
            target_component: 1,
            confirmation: 0,
        }),
        2 => MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
            mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        }),
        3 => MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
            x: rng.gen_range(-1e6..1e6),
            y: rng.gen_range(-1e6..1e6),
            z: rng.gen_range(-1e6..1e6),
            target_system: 1,
            target_component: 1,
            ..Default::default()
        }),
        4 => MavMessage::MANUAL_CONTROL(MANUAL_CONTROL_DATA {
            x: rng.r#gen(),
            y: rng.r#gen(),
            z: rng.r#gen(),
            r: rng.r#gen(),
            target: 1,
            ..Default::default()
        }),
        _ => MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: rng.r#gen(),
            ..Default::default()
        }),
    }
}

/// RSS of this process, kB (Linux; `None` elsewhere).
pub fn rss_kb() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// Memory a serving bridge grows by, kB per simulated hour: `minutes` of simulated serve at
/// full speed, RSS sampled half-way (once the report's bounded window is full) and at the
/// end.
pub fn memory_kb_per_hour(minutes: f64) -> anyhow::Result<f64> {
    let stop = Arc::new(AtomicBool::new(false));
    let opts = super::truth_serve(1, Speed::Max, false, None)?;
    let mut sitl = Sitl::new(&opts)?;
    let ticks_per_min = 60.0 * CONTROL_RATE_HZ;
    let half = (minutes.max(2.0) / 2.0 * ticks_per_min) as usize;
    for _ in 0..half {
        sitl.tick();
        sitl.events.clear();
    }
    let before = rss_kb().unwrap_or(0);
    let n = half;
    for _ in 0..n {
        sitl.tick();
        sitl.events.clear();
        sitl.service_gcs();
        if stop.load(Ordering::Relaxed) {
            break;
        }
    }
    let after = rss_kb().unwrap_or(0);
    let hours = n as f64 / CONTROL_RATE_HZ / 3600.0;
    Ok((after as f64 - before as f64) / hours)
}
