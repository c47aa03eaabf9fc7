//! Motion-capture poses against this host's clock: what `blimp record` pairs each camera frame
//! with, and what `blimp fly --truth` measures the live error against.
//!
//! Clocks: frames carry their capture time on this host (Unix time, see [`crate::camera`]); truth
//! poses carry the motion-capture system's own timestamp (`time_usec` / `usec`, Unix or boot
//! time), which [`SenderClock`] maps onto this host's clock by the smallest arrival-minus-sent
//! offset of the last [`CLOCK_WINDOW_S`] seconds. No clock needs syncing, and a pose that waited
//! in the socket while the recorder was busy (writing an image, descheduled) keeps the time it was
//! sent: the error is the link's least latency (well under a millisecond on a LAN), not its
//! jitter. A message without a timestamp (0) is stamped on arrival. [`TruthBuffer::pair`] pairs
//! a time when a truth pose was sent at most a tolerance before it and another at most the
//! tolerance after it (linear interpolation, yaw along the shorter arc).

use std::collections::VecDeque;

use mavlink::dialects::common::MavMessage;
use sim::render::Pose;

/// One motion-capture pose and when it was sent.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TruthSample {
    /// Time on the sender's clock, s (see [`SenderClock`]).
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

/// How long the arrival-minus-sent offsets are remembered, s: long enough to hold a message that
/// crossed the link without waiting, short enough that two clocks' drift (tens of ppm) stays far
/// below a millisecond.
pub const CLOCK_WINDOW_S: f64 = 10.0;

/// A jump of the sender's clock, s, beyond which its earlier timestamps are forgotten (the
/// motion-capture system restarted or its clock was set).
const CLOCK_JUMP_S: f64 = 1.0;

/// Maps a sender's timestamps onto this host's clock (sans-IO: both times are arguments).
///
/// Each message's `arrival - sent` is the clocks' offset plus that message's latency; the smallest
/// over a sliding window is the offset plus the least latency, so `sent + offset` stamps a message
/// that waited in a buffer with the time it left the sender. Clock drift between the hosts is
/// followed as old offsets leave the window.
#[derive(Clone, Debug)]
pub struct SenderClock {
    window_s: f64,
    /// (arrival s, offset s), offsets strictly increasing: the front is the window's minimum.
    offsets: VecDeque<(f64, f64)>,
    last_sent_s: Option<f64>,
}

/// What [`SenderClock::observe`] found.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Observed {
    /// The message's time on the sender's clock, s.
    pub sent_s: f64,
    /// The sender's clock jumped (by more than a second): times before this are on another clock.
    pub jumped: bool,
}

impl SenderClock {
    /// A clock remembering offsets for `window_s` seconds.
    pub fn new(window_s: f64) -> Self {
        Self {
            window_s,
            offsets: VecDeque::new(),
            last_sent_s: None,
        }
    }

    /// Host time minus sender time, s, if any message carried a time.
    pub fn offset_s(&self) -> Option<f64> {
        self.offsets.front().map(|&(_, o)| o)
    }

    /// A message that arrived at `arrival_s` (host clock), sent at `sent_s` (sender clock; `None`
    /// when it carries no time: it is taken as sent on arrival).
    pub fn observe(&mut self, sent_s: Option<f64>, arrival_s: f64) -> Observed {
        let Some(sent_s) = sent_s.filter(|t| t.is_finite()) else {
            return Observed {
                sent_s: self.to_sender(arrival_s),
                jumped: false,
            };
        };
        let offset_s = arrival_s - sent_s;
        let went_back = self
            .last_sent_s
            .is_some_and(|last| sent_s < last - CLOCK_JUMP_S);
        let went_ahead = self
            .offset_s()
            .is_some_and(|min| offset_s < min - CLOCK_JUMP_S);
        let jumped = went_back || went_ahead;
        if jumped {
            self.offsets.clear();
        }
        self.last_sent_s = Some(match self.last_sent_s {
            Some(last) if !jumped => last.max(sent_s),
            _ => sent_s,
        });
        while self.offsets.back().is_some_and(|&(_, o)| o >= offset_s) {
            self.offsets.pop_back();
        }
        self.offsets.push_back((arrival_s, offset_s));
        while self
            .offsets
            .front()
            .is_some_and(|&(t, _)| t < arrival_s - self.window_s)
        {
            self.offsets.pop_front();
        }
        Observed { sent_s, jumped }
    }

    /// A host time on the sender's clock (unchanged until a message carried a time).
    pub fn to_sender(&self, host_s: f64) -> f64 {
        host_s - self.offset_s().unwrap_or(0.0)
    }
}

/// Motion-capture poses as they arrive, kept on the sender's clock by a [`SenderClock`]: every
/// time in and out is a host time.
#[derive(Clone, Debug)]
pub struct TruthTrack {
    clock: SenderClock,
    buffer: TruthBuffer,
}

impl Default for TruthTrack {
    fn default() -> Self {
        Self {
            clock: SenderClock::new(CLOCK_WINDOW_S),
            buffer: TruthBuffer::default(),
        }
    }
}

impl TruthTrack {
    /// Keeps the pose `msg` carries, if any (see [`truth_pose`]), received at `arrival_s`.
    pub fn receive(&mut self, msg: &MavMessage, arrival_s: f64) -> Option<Pose> {
        let pose = truth_pose(msg)?;
        let seen = self.clock.observe(truth_time_s(msg), arrival_s);
        if seen.jumped {
            tracing::warn!("the motion-capture clock jumped; its earlier poses are dropped");
            self.buffer.clear();
        }
        self.buffer.push(TruthSample {
            t_s: seen.sent_s,
            pose,
        });
        Some(pose)
    }

    /// [`TruthBuffer::pair`] at host times.
    pub fn pair(&self, t_s: f64, tolerance_s: f64, now_s: f64) -> Pairing {
        let c = &self.clock;
        self.buffer
            .pair(c.to_sender(t_s), tolerance_s, c.to_sender(now_s))
    }

    /// [`TruthBuffer::prune`] at a host time.
    pub fn prune(&mut self, t_s: f64) {
        self.buffer.prune(self.clock.to_sender(t_s));
    }
}

/// Recent truth poses, in time order.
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

    /// Forgets every pose.
    pub fn clear(&mut self) {
        self.samples.clear();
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

/// The sender's timestamp of a motion-capture message, s: `None` when it is 0 (not set).
pub fn truth_time_s(msg: &MavMessage) -> Option<f64> {
    let usec = match msg {
        MavMessage::ATT_POS_MOCAP(m) => m.time_usec,
        MavMessage::VISION_POSITION_ESTIMATE(m) => m.usec,
        _ => 0,
    };
    (usec != 0).then_some(usec as f64 * 1e-6)
}

fn finite(p: Pose) -> Option<Pose> {
    let all = p
        .position_ned_m
        .iter()
        .chain([&p.yaw_rad, &p.roll_rad, &p.pitch_rad])
        .all(|v| v.is_finite());
    all.then_some(p)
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
    fn a_pose_that_waited_in_the_socket_keeps_the_time_it_was_sent() {
        // The sender's clock runs 1000 s behind this host's; the link takes 1 ms, and the recorder
        // is busy for 80 ms, then reads the eight poses (100 Hz) that waited meanwhile.
        let mut c = SenderClock::new(CLOCK_WINDOW_S);
        assert_eq!(c.to_sender(5.0), 5.0, "no offset before the first time");
        for i in 0..10 {
            let sent = f64::from(i) * 0.01;
            let seen = c.observe(Some(sent), sent + 1000.001);
            assert_eq!(seen.sent_s, sent);
        }
        for i in 10..18 {
            let sent = f64::from(i) * 0.01;
            let seen = c.observe(Some(sent), 0.18 + 1000.001);
            assert!((seen.sent_s - sent).abs() < 1e-12 && !seen.jumped);
        }
        assert!((c.offset_s().expect("offset") - 1000.001).abs() < 1e-9);
        assert!((c.to_sender(1000.101) - 0.1).abs() < 1e-9);
        // A first message that waited is corrected by the ones that follow.
        let mut late = SenderClock::new(CLOCK_WINDOW_S);
        late.observe(Some(0.0), 0.08);
        late.observe(Some(0.01), 0.081);
        assert!((late.offset_s().expect("offset") - 0.071).abs() < 1e-9);
        late.observe(Some(0.02), 0.0205);
        assert!((late.offset_s().expect("offset") - 0.0005).abs() < 1e-9);
    }

    #[test]
    fn a_track_pairs_host_times_with_poses_placed_by_their_send_time() {
        // Sent at 100 Hz from a clock 5 s behind this host's, x = t (sender time); read in two
        // batches, the second 60 ms late.
        let msg = |sent_s: f64| {
            MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA {
                time_usec: (sent_s * 1e6).round() as u64,
                q: [1.0, 0.0, 0.0, 0.0],
                x: sent_s as f32,
                ..Default::default()
            })
        };
        let mut track = TruthTrack::default();
        for i in 1..=5 {
            let sent = 100.0 + f64::from(i) * 0.01;
            assert!(track.receive(&msg(sent), sent + 5.0005).is_some());
        }
        for i in 6..=10 {
            track.receive(&msg(100.0 + f64::from(i) * 0.01), 100.16 + 5.0);
        }
        assert!(
            track
                .receive(&MavMessage::HEARTBEAT(Default::default()), 105.2)
                .is_none()
        );
        // A frame at host time 105.0825 was taken at sender time 100.082.
        let Pairing::Paired(p) = track.pair(105.0825, 0.05, 105.2) else {
            panic!("paired")
        };
        assert!(
            (p.position_ned_m[0] - 100.082).abs() < 1e-4,
            "{:?}",
            p.position_ned_m
        );
        track.prune(105.09);
        assert_eq!(track.pair(105.02, 0.005, 105.2), Pairing::NoTruth);
    }

    #[test]
    fn the_offset_follows_drift_and_forgets_a_jumped_clock() {
        let mut c = SenderClock::new(1.0);
        c.observe(Some(0.0), 0.001);
        // Every later message is 2 ms slower (drift, a longer route): the old minimum expires.
        for i in 1..=30 {
            c.observe(Some(f64::from(i) * 0.1), f64::from(i) * 0.1 + 0.003);
        }
        assert!((c.offset_s().expect("offset") - 0.003).abs() < 1e-9);
        // The motion-capture system restarts with a boot-time clock.
        let seen = c.observe(Some(0.5), 3.2);
        assert!(seen.jumped && (c.offset_s().expect("offset") - 2.7).abs() < 1e-9);
        // Its clock is set ahead by an hour.
        assert!(c.observe(Some(3600.6), 3.3).jumped);
        assert!(!c.observe(Some(3600.7), 3.4).jumped);
        // A message without a time is taken as sent on arrival.
        let none = c.observe(None, 3.5);
        assert!((none.sent_s - (3.5 - c.offset_s().expect("offset"))).abs() < 1e-9);
        assert!(!none.jumped);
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
        assert_eq!(truth_time_s(&v), None, "usec 0: no time");
        let stamped = MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA {
            time_usec: 1_700_000_000_250_000,
            ..Default::default()
        });
        assert_eq!(truth_time_s(&stamped), Some(1_700_000_000.25));
        let zero = MavMessage::ATT_POS_MOCAP(ATT_POS_MOCAP_DATA::default());
        assert!(
            truth_pose(&zero).is_none(),
            "a zero quaternion is not a pose"
        );
    }
}
