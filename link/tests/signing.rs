//! Message signing at the router, over real UDP sockets: a vehicle behind `GcsLinks` with a key,
//! and ground stations that sign (or do not, or replay, or sign with the wrong key).

use std::net::UdpSocket;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use link::endpoint::EndpointSpec;
use link::frame::{FrameDecoder, RawFrame, encode};
use link::router::GcsLinks;
use link::signing::{
    SigningKey, SigningOptions, SigningStore, TICKS_PER_S, Verifier, sign_frame, timestamp_at,
};
use link::store::StateDir;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use vehicle::params::Settings;
use vehicle::{CameraHealth, StepInput, Vehicle, VehicleConfig};

fn ready_input() -> StepInput {
    StepInput {
        pose: autopilot::PoseEstimate::default(),
        pose_valid: true,
        laser_range_m: Some(0.0),
        laser_limits_m: Some((0.04, 4.0)),
        gondola_online: true,
        camera: CameraHealth::Ok,
        ..Default::default()
    }
}

fn unix_now() -> Duration {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .expect("after 1970")
}

/// One ground station: a UDP socket talking to the vehicle's `udpin` endpoint, with its own
/// signing clock.
struct Gcs {
    socket: UdpSocket,
    decoder: FrameDecoder,
    seq: u8,
    key: SigningKey,
    link_id: u8,
    last_ts: u64,
}

impl Gcs {
    fn new(to: std::net::SocketAddr, key: SigningKey) -> Self {
        let socket = UdpSocket::bind("127.0.0.1:0").expect("bind");
        socket.connect(to).expect("connect");
        socket.set_nonblocking(true).expect("nonblocking");
        Self {
            socket,
            decoder: FrameDecoder::new(),
            seq: 0,
            key,
            link_id: 7,
            last_ts: 0,
        }
    }

    fn unsigned(&mut self, msg: &MavMessage) -> Vec<u8> {
        self.seq = self.seq.wrapping_add(1);
        let header = MavHeader {
            system_id: 255,
            component_id: 190,
            sequence: self.seq,
        };
        encode(header, msg)
    }

    /// Signed with our key at the wall clock plus `offset_ticks` (never backwards).
    fn signed_at(&mut self, msg: &MavMessage, offset_ticks: i64) -> Vec<u8> {
        let wall = timestamp_at(unix_now()).saturating_add_signed(offset_ticks);
        let ts = wall.max(self.last_ts + 1);
        self.last_ts = ts;
        let frame = self.unsigned(msg);
        sign_frame(&self.key, self.link_id, ts, &frame).expect("sign")
    }

    fn signed(&mut self, msg: &MavMessage) -> Vec<u8> {
        self.signed_at(msg, 0)
    }

    fn send(&self, bytes: &[u8]) {
        self.socket.send(bytes).expect("send");
    }

    /// Everything received so far, as frames.
    fn received(&mut self) -> Vec<RawFrame> {
        let mut buf = [0u8; 2048];
        while let Ok(n) = self.socket.recv(&mut buf) {
            self.decoder.push(&buf[..n]);
        }
        std::iter::from_fn(|| self.decoder.next_frame()).collect()
    }
}

struct Rig {
    links: GcsLinks,
    vehicle: Vehicle,
    now: Duration,
}

impl Rig {
    fn new(options: &SigningOptions, state: Option<&StateDir>) -> (Self, std::net::SocketAddr) {
        let spec: EndpointSpec = "udpin:127.0.0.1:0".parse().expect("spec");
        let mut links = GcsLinks::open(&[spec], 1, 1).expect("open");
        links.enable_signing(options, state).expect("signing");
        let addr = links.endpoints()[0].local_addr().expect("addr");
        let mut vehicle = Vehicle::new(VehicleConfig::default(), Settings::default());
        vehicle.step(Duration::ZERO, &ready_input());
        (
            Self {
                links,
                vehicle,
                now: Duration::ZERO,
            },
            addr,
        )
    }

    /// Lets the frames sent arrive, hands them to the vehicle, steps it and sends its answers.
    fn exchange(&mut self) {
        for _ in 0..5 {
            std::thread::sleep(Duration::from_millis(10));
            self.now += Duration::from_millis(10);
            self.links.poll(self.now, &mut self.vehicle);
            self.vehicle.step(self.now, &ready_input());
            while let Some(ev) = self.vehicle.poll_event() {
                if let vehicle::VehicleEvent::Persist { token, .. } = ev {
                    self.vehicle.persisted(token, Ok(()));
                }
            }
            self.links.flush_vehicle(&mut self.vehicle);
        }
    }

    fn gcs_timeout_s(&self) -> f64 {
        self.vehicle.settings().failsafe.gcs_timeout_s
    }
}

fn key() -> SigningKey {
    SigningKey::from_passphrase("blimp router test")
}

fn with_key() -> SigningOptions {
    SigningOptions {
        key: Some(key()),
        allow_unsigned_loopback: false,
    }
}

fn arm() -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: 1.0,
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        target_system: 1,
        target_component: 1,
        ..Default::default()
    })
}

fn param_set(value: f32) -> MavMessage {
    let mut id = [0u8; 16];
    id[..14].copy_from_slice(b"FS_GCS_TIMEOUT");
    MavMessage::PARAM_SET(PARAM_SET_DATA {
        param_value: value,
        target_system: 1,
        target_component: 1,
        param_id: id.into(),
        param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
    })
}

fn mission_count() -> MavMessage {
    MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
        count: 2,
        target_system: 1,
        target_component: 1,
        mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION,
        opaque_id: 0,
    })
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

fn decoded(frames: &[RawFrame]) -> Vec<MavMessage> {
    frames
        .iter()
        .filter_map(|f| f.decode().ok().map(|(_, m)| m))
        .collect()
}

fn has_ack(msgs: &[MavMessage], cmd: MavCmd) -> bool {
    msgs.iter()
        .any(|m| matches!(m, MavMessage::COMMAND_ACK(a) if a.command == cmd))
}

fn has_mission_request(msgs: &[MavMessage]) -> bool {
    msgs.iter()
        .any(|m| matches!(m, MavMessage::MISSION_REQUEST_INT(_)))
}

#[test]
fn unsigned_frames_change_nothing_and_signed_ones_work() {
    let (mut rig, addr) = Rig::new(&with_key(), None);
    let mut gcs = Gcs::new(addr, key());
    let before = rig.gcs_timeout_s();
    for msg in [arm(), param_set(42.0), mission_count(), gcs_heartbeat()] {
        let bytes = gcs.unsigned(&msg);
        gcs.send(&bytes);
    }
    rig.exchange();
    let got = gcs.received();
    let msgs = decoded(&got);
    assert!(!rig.vehicle.autopilot().armed(), "unsigned arm armed");
    assert!(!has_ack(&msgs, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM));
    assert_eq!(rig.gcs_timeout_s(), before, "unsigned PARAM_SET changed it");
    assert!(
        !has_mission_request(&msgs),
        "unsigned MISSION_COUNT started an upload"
    );
    assert_eq!(
        rig.vehicle.last_gcs_heartbeat(),
        None,
        "unsigned GCS heartbeat counted"
    );
    assert_eq!(rig.links.stats().signing.verify.unsigned, 4);
    assert_eq!(rig.links.stats().to_vehicle, 0);

    // Everything the vehicle sent is signed, and verifies with the key.
    assert!(!got.is_empty(), "the vehicle talks (heartbeats)");
    let mut verifier = Verifier::new(key());
    let clock = timestamp_at(unix_now());
    for f in &got {
        assert!(
            f.is_signed(),
            "unsigned frame {} from the vehicle",
            f.message_id
        );
        verifier.verify(f, clock).expect("the vehicle's signature");
    }

    // The same, signed.
    let unsigned_done = rig.now;
    for msg in [arm(), param_set(42.0), mission_count(), gcs_heartbeat()] {
        let bytes = gcs.signed(&msg);
        gcs.send(&bytes);
    }
    rig.exchange();
    let msgs = decoded(&gcs.received());
    assert!(rig.vehicle.autopilot().armed(), "signed arm");
    assert!(has_ack(&msgs, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM));
    assert_eq!(rig.gcs_timeout_s(), 42.0);
    assert!(has_mission_request(&msgs), "signed MISSION_COUNT");
    assert!(
        rig.vehicle
            .last_gcs_heartbeat()
            .is_some_and(|t| t > unsigned_done),
        "signed GCS heartbeat not counted"
    );
    assert_eq!(rig.links.stats().signing.verify.accepted, 4);
}

#[test]
fn replayed_future_and_badly_signed_frames_are_rejected() {
    let (mut rig, addr) = Rig::new(&with_key(), None);
    let mut gcs = Gcs::new(addr, key());
    let first = gcs.signed(&param_set(20.0));
    gcs.send(&first);
    rig.exchange();
    assert_eq!(rig.gcs_timeout_s(), 20.0);
    let second = gcs.signed(&param_set(30.0));
    gcs.send(&second);
    rig.exchange();
    assert_eq!(rig.gcs_timeout_s(), 30.0);
    // Replays: the first one (older timestamp), then the second one (the same bytes twice).
    gcs.send(&first);
    gcs.send(&second);
    rig.exchange();
    assert_eq!(rig.gcs_timeout_s(), 30.0, "a replay changed the parameter");
    assert_eq!(rig.links.stats().signing.verify.replayed, 2);

    // Two minutes in the future.
    let future = gcs.signed_at(&param_set(40.0), 120 * TICKS_PER_S as i64);
    gcs.send(&future);
    rig.exchange();
    assert_eq!(rig.gcs_timeout_s(), 30.0);
    assert_eq!(rig.links.stats().signing.verify.too_far_ahead, 1);

    // Signed with another key, and a correctly signed frame with one signature byte flipped.
    let mut intruder = Gcs::new(addr, SigningKey::from_passphrase("guessed"));
    let wrong = intruder.signed(&param_set(50.0));
    intruder.send(&wrong);
    let mut flipped = gcs.signed(&param_set(60.0));
    let last = flipped.len() - 1;
    flipped[last] ^= 0x80;
    gcs.send(&flipped);
    rig.exchange();
    assert_eq!(rig.gcs_timeout_s(), 30.0);
    let s = rig.links.stats().signing.verify;
    assert_eq!(s.bad_signature, 2, "{s:?}");
    assert_eq!((s.accepted, s.rejected()), (2, 5), "{s:?}");
}

#[test]
fn only_verified_frames_are_routed_and_they_keep_their_signature() {
    let b = UdpSocket::bind("127.0.0.1:0").expect("bind");
    b.set_read_timeout(Some(Duration::from_millis(300)))
        .expect("timeout");
    let specs: Vec<EndpointSpec> = [
        "udpin:127.0.0.1:0".to_string(),
        format!("udpout:{}", b.local_addr().expect("addr")),
    ]
    .iter()
    .map(|s| s.parse().expect("spec"))
    .collect();
    let mut links = GcsLinks::open(&specs, 1, 1).expect("open");
    links.enable_signing(&with_key(), None).expect("signing");
    let mut vehicle = Vehicle::new(VehicleConfig::default(), Settings::default());
    let to = links.endpoints()[0].local_addr().expect("addr");
    // A broadcast heartbeat from GCS A, unsigned then signed; B hears only the signed one.
    let mut gcs = Gcs::new(to, key());
    let unsigned = gcs.unsigned(&gcs_heartbeat());
    let signed = gcs.signed(&gcs_heartbeat());
    gcs.send(&unsigned);
    gcs.send(&signed);
    std::thread::sleep(Duration::from_millis(50));
    links.poll(Duration::ZERO, &mut vehicle);
    let mut buf = [0u8; 512];
    let mut heard = Vec::new();
    while let Ok(n) = b.recv(&mut buf) {
        let f = RawFrame::from_bytes(buf[..n].to_vec()).expect("frame");
        if f.system_id == 255 {
            heard.push(buf[..n].to_vec());
        }
    }
    assert_eq!(
        heard,
        vec![signed],
        "routed unchanged, and only the signed one"
    );
    assert_eq!(links.stats().routed, 1);
}

#[test]
fn unsigned_loopback_is_let_in_only_when_asked() {
    let open = SigningOptions {
        key: Some(key()),
        allow_unsigned_loopback: true,
    };
    let (mut rig, addr) = Rig::new(&open, None);
    let mut gcs = Gcs::new(addr, key());
    let bytes = gcs.unsigned(&param_set(25.0));
    gcs.send(&bytes);
    rig.exchange();
    assert_eq!(rig.gcs_timeout_s(), 25.0);
    assert_eq!(rig.links.stats().signing.unsigned_loopback, 1);
    // What the vehicle sends is still signed.
    assert!(gcs.received().iter().all(RawFrame::is_signed));
}

fn setup_signing(new: &SigningKey) -> MavMessage {
    MavMessage::SETUP_SIGNING(SETUP_SIGNING_DATA {
        initial_timestamp: timestamp_at(unix_now()),
        target_system: 1,
        target_component: 1,
        secret_key: *new.as_bytes(),
    })
}

#[test]
fn setup_signing_over_a_signed_link_changes_the_key_and_persists_it() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().expect("tempdir");
    let state = StateDir::open(dir.path()).expect("state dir");
    let new = SigningKey::from_passphrase("rotated");
    let (mut rig, addr) = Rig::new(&with_key(), Some(&state));
    let mut gcs = Gcs::new(addr, key());
    // Unsigned: refused, the key stays.
    let bytes = gcs.unsigned(&setup_signing(&new));
    gcs.send(&bytes);
    rig.exchange();
    assert_eq!(rig.links.signing_key(), Some(&key()));
    assert_eq!(rig.links.stats().signing.setup_refused, 1);
    // Signed with the current key: obeyed.
    let bytes = gcs.signed(&setup_signing(&new));
    gcs.send(&bytes);
    rig.exchange();
    assert_eq!(rig.links.signing_key(), Some(&new));
    assert_eq!(rig.links.stats().signing.setup_accepted, 1);
    let store = SigningStore::new(state.clone());
    let mode = std::fs::metadata(store.path())
        .expect("state file")
        .permissions()
        .mode();
    assert_eq!(mode & 0o777, 0o600);
    let stored = store.load().expect("load").expect("some");
    assert_eq!(stored.key, Some(new.to_hex()));
    assert!(stored.timestamp > timestamp_at(unix_now()));
    // The old key no longer works; the new one does; the vehicle signs with the new one.
    gcs.received();
    let old = gcs.signed(&param_set(33.0));
    gcs.send(&old);
    rig.exchange();
    assert_ne!(rig.gcs_timeout_s(), 33.0);
    let frames = gcs.received();
    assert!(!frames.is_empty());
    let mut v = Verifier::new(new.clone());
    let clock = timestamp_at(unix_now()) + TICKS_PER_S;
    assert!(frames.iter().all(|f| v.verify(f, clock).is_ok()));
    gcs.key = new.clone();
    let fresh = gcs.signed(&param_set(34.0));
    gcs.send(&fresh);
    rig.exchange();
    assert_eq!(rig.gcs_timeout_s(), 34.0);

    // A restart with the same state dir and the same --signing-key file: the new key.
    drop(rig);
    let (rig, _) = Rig::new(&with_key(), Some(&state));
    assert_eq!(rig.links.signing_key(), Some(&new));
}

#[test]
fn endpoints_say_where_each_frame_came_from() {
    use link::endpoint::{Endpoint, RecvLimits, Source as FrameSource};
    let mut ep = Endpoint::open(&"udpin:127.0.0.1:0".parse().expect("spec")).expect("bind");
    let to = ep.local_addr().expect("addr");
    let a = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let b = UdpSocket::bind("127.0.0.1:0").expect("bind");
    let mut gcs = Gcs::new(to, key());
    a.send_to(&gcs.unsigned(&gcs_heartbeat()), to)
        .expect("send");
    b.send_to(&gcs.unsigned(&gcs_heartbeat()), to)
        .expect("send");
    std::thread::sleep(Duration::from_millis(50));
    let mut got = Vec::new();
    ep.recv(&mut got, RecvLimits::per_poll(std::time::Instant::now()))
        .expect("poll");
    let mut sources: Vec<FrameSource> = got.iter().map(|r| r.source).collect();
    sources.sort_by_key(|s| format!("{s:?}"));
    let mut want = vec![
        FrameSource::Udp(a.local_addr().expect("addr")),
        FrameSource::Udp(b.local_addr().expect("addr")),
    ];
    want.sort_by_key(|s| format!("{s:?}"));
    assert_eq!(sources, want);
    assert!(sources.iter().all(FrameSource::is_loopback));
    assert!(!FrameSource::Serial.is_loopback());
}
