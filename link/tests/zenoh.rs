//! The Zenoh mirror end to end: GcsLinks with the mirror's tap sends to a UDP endpoint, and a
//! separate Zenoh session subscribes. What arrives on Zenoh must equal, field by field, what
//! went out on MAVLink.

use std::net::UdpSocket;
use std::time::{Duration, Instant};

use link::endpoint::EndpointSpec;
use link::frame::RawFrame;
use link::mirror::{Mirror, MirrorConfig, PoseSample, VehicleStatus, free_tcp_port};
use link::router::GcsLinks;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use vehicle::modes::VehicleMode;
use zenoh::handlers::FifoChannelHandler;
use zenoh::sample::{Sample, SampleKind};

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .expect("runtime")
}

fn block<F: std::future::IntoFuture>(rt: &tokio::runtime::Runtime, f: F) -> F::Output {
    rt.block_on(f.into_future())
}

fn messages() -> Vec<MavMessage> {
    vec![
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: VehicleMode::Auto(autopilot::Mode::Auto).custom_mode(),
            mavtype: MavType::MAV_TYPE_AIRSHIP,
            autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }),
        MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present:
                MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION,
            onboard_control_sensors_health:
                MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION,
            voltage_battery: 3912,
            current_battery: 123,
            battery_remaining: 77,
            ..SYS_STATUS_DATA::default()
        }),
        MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: 1000,
            roll: 0.01,
            pitch: -0.02,
            yaw: 1.25,
            rollspeed: 0.001,
            pitchspeed: 0.002,
            yawspeed: -0.3,
        }),
        MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: 1001,
            x: 1.0,
            y: -0.75,
            z: -1.8,
            vx: 0.1,
            vy: 0.2,
            vz: -0.05,
        }),
        MavMessage::MISSION_CURRENT(MISSION_CURRENT_DATA {
            seq: 2,
            total: 4,
            mission_state: MissionState::MISSION_STATE_ACTIVE,
            mission_mode: 1,
            ..MISSION_CURRENT_DATA::default()
        }),
        MavMessage::STATUSTEXT(STATUSTEXT_DATA {
            severity: MavSeverity::MAV_SEVERITY_INFO,
            text: "mirror test".into(),
            ..STATUSTEXT_DATA::default()
        }),
    ]
}

#[derive(serde::Deserialize)]
struct Json {
    header: MavHeader,
    message: MavMessage,
}

fn recv(
    sub: &zenoh::pubsub::Subscriber<FifoChannelHandler<Sample>>,
    within: Duration,
) -> Option<Sample> {
    let end = Instant::now() + within;
    while Instant::now() < end {
        if let Ok(Some(s)) = sub.try_recv() {
            return Some(s);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    None
}

#[test]
fn mirror_publishes_what_went_out_on_mavlink() {
    let rt = runtime();
    let port = free_tcp_port().expect("port");
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let config = MirrorConfig {
        listen: vec![endpoint.clone()],
        ..MirrorConfig::default()
    };
    let mirror = Mirror::start(&config, 1, "truth").expect("mirror starts");

    // The observer: another session, a client of the mirror's peer.
    let observer = block(
        &rt,
        zenoh::open(
            link::mirror::session_config(
                None,
                link::mirror::ZenohMode::Client,
                &[],
                &[endpoint],
                false,
            )
            .expect("config"),
        ),
    )
    .expect("observer session");
    let live = block(
        &rt,
        observer
            .liveliness()
            .declare_subscriber("blimp/*/online")
            .history(true),
    )
    .expect("liveliness subscriber");
    let json_sub = block(&rt, observer.declare_subscriber("mavlink/**")).expect("json subscriber");
    let raw_sub =
        block(&rt, observer.declare_subscriber("mavlink_raw/out")).expect("raw subscriber");
    let pose_sub =
        block(&rt, observer.declare_subscriber("blimp/1/pose")).expect("pose subscriber");
    let up = recv(&live, Duration::from_secs(5)).expect("liveliness token");
    assert_eq!(up.key_expr().as_str(), "blimp/1/online");
    assert_eq!(up.kind(), SampleKind::Put);
    // Declarations propagate asynchronously: let the subscribers reach the mirror.
    std::thread::sleep(Duration::from_millis(300));

    let udp = UdpSocket::bind("127.0.0.1:0").expect("udp");
    udp.set_read_timeout(Some(Duration::from_secs(2)))
        .expect("timeout");
    let spec: EndpointSpec = format!("udpout:{}", udp.local_addr().expect("addr"))
        .parse()
        .expect("spec");
    let mut links = GcsLinks::open(&[spec], 1, 1).expect("links");
    links.add_tap(Box::new(mirror.tap()));

    let sent = messages();
    for m in &sent {
        links.send(m);
    }
    assert!(mirror.flush(Duration::from_secs(2)), "mirror drained");

    for m in &sent {
        let mut buf = [0u8; 300];
        let n = udp.recv(&mut buf).expect("udp frame");
        let frame = RawFrame::from_bytes(buf[..n].to_vec()).expect("frame");
        let (header, on_udp) = frame.decode().expect("decodes");
        assert_eq!(&on_udp, m);

        let raw = recv(&raw_sub, Duration::from_secs(2)).expect("raw sample");
        assert_eq!(
            raw.encoding().to_string(),
            "application/octet-stream;mavlink"
        );
        assert_eq!(raw.payload().to_bytes().as_ref(), &buf[..n], "raw frame");

        let js = recv(&json_sub, Duration::from_secs(2)).expect("json sample");
        assert_eq!(js.encoding().to_string(), "application/json;mavlink");
        assert_eq!(
            js.key_expr().as_str(),
            format!("mavlink/1/1/{}", mavlink::Message::message_name(m))
        );
        let text = js.payload().try_to_string().expect("utf-8").into_owned();
        let value: serde_json::Value = serde_json::from_str(&text).expect("json");
        assert_eq!(
            value["message"]["type"],
            mavlink::Message::message_name(m),
            "{text}"
        );
        let parsed: Json = serde_json::from_str(&text).expect("{header, message}");
        assert_eq!(parsed.header, header, "header");
        assert_eq!(parsed.message, on_udp, "message, field by field");
    }

    let pose = recv(&pose_sub, Duration::from_secs(2)).expect("pose sample");
    let pose: PoseSample = serde_json::from_slice(&pose.payload().to_bytes()).expect("pose json");
    assert_eq!((pose.x, pose.y, pose.z), (1.0, -0.75, -1.8));
    assert_eq!((pose.yaw, pose.yaw_rate), (1.25, -0.3));
    assert_eq!((pose.vx, pose.vy, pose.vz), (0.1, 0.2, -0.05));
    assert_eq!(pose.source, "truth");
    assert_eq!(pose.quality, Some(1.0));
    assert_eq!(pose.time_boot_ms, 1001);

    let replies = block(
        &rt,
        observer
            .get("blimp/1/status")
            .timeout(Duration::from_secs(2)),
    )
    .expect("get");
    let reply = replies.recv().expect("a status reply");
    let sample = reply.result().expect("ok reply");
    let status: VehicleStatus =
        serde_json::from_slice(&sample.payload().to_bytes()).expect("status json");
    assert_eq!(status.system_id, 1);
    assert_eq!(status.mode.as_deref(), Some("Mission"));
    assert_eq!(status.armed, Some(true));
    let mission = status.mission.expect("mission");
    assert_eq!((mission.seq, mission.total), (2, 4));
    let battery = status.battery.expect("battery");
    assert_eq!(battery.voltage_v, Some(3.912));
    assert_eq!(battery.remaining_pct, Some(77));
    assert_eq!(status.localization.map(|l| l.healthy), Some(true));
    assert_eq!(status.published, sent.len() as u64);
    assert_eq!(status.dropped, 0);
    assert_eq!(mirror.stats().dropped, 0);

    // The liveliness token vanishes with the mirror.
    drop(links);
    drop(mirror);
    let down = recv(&live, Duration::from_secs(5)).expect("token withdrawn");
    assert_eq!(down.key_expr().as_str(), "blimp/1/online");
    assert_eq!(down.kind(), SampleKind::Delete);
    block(&rt, observer.close()).expect("close");
}

#[test]
fn observer_sees_two_blimps_apart() {
    let port = free_tcp_port().expect("port");
    let endpoint = format!("tcp/127.0.0.1:{port}");
    // The observer listens; two mirrors connect to it.
    let observer = link::mirror::Observer::open(&link::mirror::ObserverConfig {
        connect: Vec::new(),
        listen: vec![endpoint.clone()],
        ..Default::default()
    })
    .expect("observer");
    let _mirrors: Vec<Mirror> = [1u8, 2]
        .iter()
        .map(|&id| {
            Mirror::start(
                &MirrorConfig {
                    listen: vec!["tcp/127.0.0.1:0".into()],
                    connect: vec![endpoint.clone()],
                    ..MirrorConfig::default()
                },
                id,
                "truth",
            )
            .expect("mirror")
        })
        .collect();
    let mut seen = Vec::new();
    let end = Instant::now() + Duration::from_secs(10);
    while seen.len() < 2 && Instant::now() < end {
        if let Some(link::mirror::ObserverEvent::Online(id)) =
            observer.recv_timeout(Duration::from_millis(50))
            && !seen.contains(&id)
        {
            seen.push(id);
        }
    }
    seen.sort_unstable();
    assert_eq!(seen, vec![1, 2]);
    std::thread::sleep(Duration::from_millis(300));
    let mut ids: Vec<u8> = observer
        .query_status(None, Duration::from_secs(2))
        .iter()
        .map(|s| s.system_id)
        .collect();
    ids.sort_unstable();
    assert_eq!(ids, vec![1, 2]);
    assert_eq!(observer.online(Duration::from_secs(2)), vec![1, 2]);
}

/// The read-only deployment: the mirror as a router with an ACL that denies, on ingress,
/// every put, delete, queryable and liveliness token from others. Telemetry and status
/// queries still reach observers; a client's put is dropped at the router.
#[test]
fn acl_router_keeps_the_mirror_read_only() {
    let rt = runtime();
    let port = free_tcp_port().expect("port");
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let dir = tempfile::tempdir().expect("tempdir");
    let acl = dir.path().join("router.json5");
    std::fs::write(
        &acl,
        r#"{
  access_control: {
    enabled: true,
    default_permission: "allow",
    rules: [{
      id: "read-only",
      messages: ["put", "delete", "declare_queryable", "liveliness_token"],
      flows: ["ingress"],
      permission: "deny",
      key_exprs: ["blimp/**", "mavlink/**", "mavlink_raw/**"],
    }],
    subjects: [{ id: "anyone" }],
    policies: [{ rules: ["read-only"], subjects: ["anyone"] }],
  },
}"#,
    )
    .expect("acl file");
    let mirror = Mirror::start(
        &MirrorConfig {
            mode: link::mirror::ZenohMode::Router,
            listen: vec![endpoint.clone()],
            config_file: Some(acl),
            ..MirrorConfig::default()
        },
        1,
        "truth",
    )
    .expect("router mirror");
    let client = || {
        block(
            &rt,
            zenoh::open(
                link::mirror::session_config(
                    None,
                    link::mirror::ZenohMode::Client,
                    &[],
                    std::slice::from_ref(&endpoint),
                    false,
                )
                .expect("config"),
            ),
        )
        .expect("client")
    };
    let observer = client();
    let intruder = client();
    let sub = block(&rt, observer.declare_subscriber("blimp/**")).expect("subscriber");
    let live = block(
        &rt,
        observer
            .liveliness()
            .declare_subscriber("blimp/*/online")
            .history(true),
    )
    .expect("liveliness");
    assert!(recv(&live, Duration::from_secs(5)).is_some(), "token");
    std::thread::sleep(Duration::from_millis(300));

    block(&rt, intruder.put("blimp/1/cmd", "arm")).expect("put accepted locally");
    let mut links = GcsLinks::open(&[], 1, 1).expect("links");
    links.add_tap(Box::new(mirror.tap()));
    links.send(&MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        x: 0.5,
        ..LOCAL_POSITION_NED_DATA::default()
    }));
    assert!(mirror.flush(Duration::from_secs(2)));
    let mut keys = Vec::new();
    while let Some(s) = recv(&sub, Duration::from_millis(500)) {
        keys.push(s.key_expr().as_str().to_string());
    }
    assert!(keys.contains(&"blimp/1/pose".to_string()), "{keys:?}");
    assert!(
        !keys.contains(&"blimp/1/cmd".to_string()),
        "the ACL drops puts: {keys:?}"
    );
    let replies = block(
        &rt,
        observer
            .get("blimp/1/status")
            .timeout(Duration::from_secs(2)),
    )
    .expect("get");
    assert!(
        replies.recv().is_ok_and(|r| r.result().is_ok()),
        "status still answers"
    );
    drop(links);
    drop(mirror);
}

/// `cargo test --release -p link --test zenoh -- --ignored --nocapture bench`
#[test]
#[ignore = "benchmark"]
fn bench() {
    let r = link::mirror::bench_mirror(2000, &[1000.0, 5000.0, 10000.0, 20000.0, 40000.0], 5000)
        .expect("bench");
    println!("{r:#?}");
}
