//! `Vehicle` on fake time: a script of messages (through the frame decoder), control steps,
//! timeouts and persistence confirmations. Invariants: no panic, the outbox stays bounded by
//! `OUTBOX_LIMIT` (plus what one message may add), motor commands finite and within [-1, 1],
//! and every `Persist` event confirmed (or failed) without losing the vehicle.

#![no_main]

#[path = "common.rs"]
mod common;

use std::time::Duration;

use common::{Bytes, GCS_MESSAGE_IDS, message, time_step};
use libfuzzer_sys::fuzz_target;
use link::frame::FrameDecoder;
use vehicle::params::Settings;
use vehicle::{OUTBOX_LIMIT, StepInput, Vehicle, VehicleConfig, VehicleEvent};

/// Most messages one handled message, step or timeout may add past the limit.
const FAN_OUT: usize = 64;

fn input(b: &mut Bytes<'_>) -> StepInput {
    let flags = b.u8();
    let pos = |b: &mut Bytes<'_>| f64::from(b.u8() as i8) / 16.0;
    StepInput {
        pose: autopilot_pose(pos(b), pos(b), -pos(b).abs(), pos(b)),
        pose_valid: flags & 1 != 0,
        laser_range_m: (flags & 2 != 0).then(|| f64::from(b.u8()) / 50.0),
        laser_limits_m: Some((0.04, 4.0)),
        gondola_online: flags & 4 != 0,
        ..Default::default()
    }
}

fn autopilot_pose(x: f64, y: f64, z: f64, yaw: f64) -> autopilot::PoseEstimate {
    autopilot::PoseEstimate {
        position_ned_m: [x, y, z],
        yaw_rad: yaw,
        ..Default::default()
    }
}

fuzz_target!(|data: &[u8]| {
    let mut b = Bytes::new(data);
    let mut v = Vehicle::new(VehicleConfig::default(), Settings::default());
    let mut decoder = FrameDecoder::new();
    let mut now = Duration::ZERO;
    let mut last_input = StepInput::default();
    let mut pending: Vec<u64> = Vec::new();
    let mut ops = 0;
    while !b.is_empty() && ops < 512 {
        ops += 1;
        now += time_step(&mut b);
        match b.u8() % 8 {
            0..=3 => {
                if let Some(m) = message(&mut b, GCS_MESSAGE_IDS, &mut decoder) {
                    v.handle_message(now, &m.header, &m.message);
                }
            }
            4 => v.handle_timeout(now),
            5 | 6 => {
                last_input = input(&mut b);
                let motors = v.step(now, &last_input);
                for m in motors {
                    assert!(
                        m.is_finite() && (-1.0..=1.0).contains(&m),
                        "motor command {m}"
                    );
                }
            }
            _ => {
                // Confirm or fail the oldest outstanding write.
                if !pending.is_empty() {
                    let token = pending.remove(0);
                    let ok = b.u8() % 4 != 0;
                    v.persisted(token, if ok { Ok(()) } else { Err("disk full".into()) });
                }
            }
        }
        while let Some(e) = v.poll_event() {
            if let VehicleEvent::Persist { token, .. } = e {
                pending.push(token);
            }
        }
        // The driver drains after a step; after messages it may lag (the input says).
        if b.u8() & 1 == 0 {
            let mut n = 0;
            while v.poll_transmit().is_some() {
                n += 1;
            }
            assert!(n <= OUTBOX_LIMIT + FAN_OUT, "outbox held {n} messages");
        }
    }
    let _ = (v.mode(), v.last_output(), last_input);
});
