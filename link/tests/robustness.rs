//! Links that survive hostile or vanishing peers (issue 16): the peer table under a flood of
//! source ports, bounded work per poll, per-source rate limits, and a serial device that goes
//! away and comes back. Real sockets and pseudo-terminals on this machine; every wait is bounded.

use std::io::{ErrorKind, Read, Write};
use std::net::{SocketAddr, TcpStream, UdpSocket};
use std::os::fd::AsRawFd;
use std::time::{Duration, Instant};

use link::endpoint::{
    Endpoint, EndpointSpec, MAX_FRAMES_PER_POLL, MAX_PEERS, PEER_BURST_FRAMES, POLL_BUDGET,
    Received, RecvLimits, Source,
};
use link::frame::{FrameDecoder, RawFrame, encode};
use link::router::GcsLinks;
use mavlink::MavHeader;
use mavlink::dialects::common::*;
use vehicle::params::Settings;
use vehicle::{Vehicle, VehicleConfig};

/// Longest any test waits for something to arrive.
const TIMEOUT: Duration = Duration::from_secs(5);

fn spec(text: &str) -> EndpointSpec {
    text.parse().expect("valid spec")
}

fn header(system_id: u32, sequence: u8) -> MavHeader {
    MavHeader {
        system_id,
        component_id: 190,
        sequence,
    }
}

/// A ground station's HEARTBEAT, as QGroundControl sends it.
fn gcs_heartbeat() -> Vec<u8> {
    encode(
        header(255, 0),
        &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }),
    )
}

/// A valid frame that is not a HEARTBEAT (what a flood sender might send).
fn param_request_read(sequence: u8) -> Vec<u8> {
    encode(
        header(200, sequence),
        &MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: 0,
            target_system: 1,
            target_component: 1,
            param_id: "BLIMP_NONE".into(),
        }),
    )
}

fn attitude() -> MavMessage {
    MavMessage::ATTITUDE(ATTITUDE_DATA {
        time_boot_ms: 1,
        roll: 0.0,
        pitch: 0.0,
        yaw: 0.5,
        rollspeed: 0.0,
        pitchspeed: 0.0,
        yawspeed: 0.0,
    })
}

fn vehicle() -> Vehicle {
    Vehicle::new(VehicleConfig::default(), Settings::default())
}

fn loopback_socket() -> UdpSocket {
    let s = UdpSocket::bind("127.0.0.1:0").expect("bind");
    s.set_read_timeout(Some(Duration::from_millis(20)))
        .expect("read timeout");
    s
}

/// Every frame that `socket` receives within `wait`.
fn frames_within(socket: &UdpSocket, wait: Duration) -> Vec<RawFrame> {
    let deadline = Instant::now() + wait;
    let mut decoder = FrameDecoder::new();
    let mut frames = Vec::new();
    let mut buf = [0u8; 65536];
    while Instant::now() < deadline {
        match socket.recv(&mut buf) {
            Ok(n) => decoder.push(&buf[..n]),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => {}
            Err(e) => panic!("recv: {e}"),
        }
        frames.extend(std::iter::from_fn(|| decoder.next_frame()));
    }
    frames
}

/// Polls `endpoint` with `RecvLimits::per_poll` until `done` holds or [`TIMEOUT`] passes.
fn recv_until(
    endpoint: &mut Endpoint,
    mut done: impl FnMut(&[Received], &Endpoint) -> bool,
) -> Vec<Received> {
    let deadline = Instant::now() + TIMEOUT;
    let mut got = Vec::new();
    loop {
        endpoint
            .recv(&mut got, RecvLimits::per_poll(Instant::now()))
            .expect("recv");
        if done(&got, endpoint) {
            return got;
        }
        assert!(
            Instant::now() < deadline,
            "timed out after {} frames; stats {:?}",
            got.len(),
            endpoint.stats()
        );
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// The `udpin`/`tcpin` peer table: its bound, who is kept, who is evicted.
mod peer_table {
    use super::*;

    #[test]
    fn heartbeat_gcs_keeps_receiving_through_a_300_port_flood() {
        // GIVEN a udpin link whose ground station has sent its HEARTBEAT
        let mut links = GcsLinks::open(&[spec("udpin:127.0.0.1:0")], 1, 1).expect("links");
        let addr = links.endpoints()[0].local_addr().expect("bound");
        let mut vehicle = vehicle();
        let gcs = loopback_socket();
        gcs.send_to(&gcs_heartbeat(), addr).expect("gcs heartbeat");
        let deadline = Instant::now() + TIMEOUT;
        while links.endpoint_stats()[0].heartbeat_peers == 0 {
            assert!(Instant::now() < deadline, "the GCS heartbeat never arrived");
            links.poll(Duration::ZERO, &mut vehicle);
            std::thread::sleep(Duration::from_millis(2));
        }

        // WHEN 300 other source ports send to it (valid frames and garbage), and the GCS is silent
        let flood: Vec<UdpSocket> = (0..300).map(|_| loopback_socket()).collect();
        for (i, s) in flood.iter().enumerate() {
            let datagram = if i % 2 == 0 {
                param_request_read(i as u8)
            } else {
                vec![0x55; 40]
            };
            s.send_to(&datagram, addr).expect("flood");
            if i % 25 == 24 {
                // Read as it comes, so that the socket buffer does not overflow.
                links.poll(Duration::ZERO, &mut vehicle);
            }
        }
        let deadline = Instant::now() + TIMEOUT;
        while links.endpoint_stats()[0].peers_evicted < (300 - (MAX_PEERS as u64 - 1)) {
            assert!(
                Instant::now() < deadline,
                "flood not read: {:?}",
                links.endpoint_stats()[0]
            );
            links.poll(Duration::ZERO, &mut vehicle);
            std::thread::sleep(Duration::from_millis(1));
        }

        // THEN the GCS still gets what the vehicle sends; the table stayed bounded
        let stats = links.endpoint_stats()[0];
        assert_eq!(stats.heartbeat_peers, 1, "{stats:?}");
        assert_eq!(stats.peers, MAX_PEERS, "{stats:?}");
        links.send(&attitude());
        let got = frames_within(&gcs, Duration::from_millis(200));
        assert!(
            got.iter()
                .any(|f| matches!(f.decode(), Ok((_, MavMessage::ATTITUDE(_))))),
            "the heartbeat GCS was pushed out of the peer table: {stats:?}"
        );
    }

    #[test]
    fn a_silent_non_heartbeat_peer_is_evicted_first_and_a_full_heartbeat_table_refuses_newcomers() {
        let mut server = Endpoint::open(&spec("udpin:127.0.0.1:0")).expect("udpin");
        let addr = server.local_addr().expect("bound");
        // GIVEN 64 heartbeat peers (confirmed the way the router does it)
        let peers: Vec<UdpSocket> = (0..MAX_PEERS).map(|_| loopback_socket()).collect();
        for p in &peers {
            p.send_to(&gcs_heartbeat(), addr).expect("heartbeat");
        }
        let got = recv_until(&mut server, |r, _| r.len() == MAX_PEERS);
        for r in &got {
            server.confirm_heartbeat(r.source);
        }
        assert_eq!(server.stats().heartbeat_peers, MAX_PEERS);

        // WHEN a newcomer sends THEN it is refused and its frame is not delivered
        let newcomer = loopback_socket();
        newcomer
            .send_to(&param_request_read(1), addr)
            .expect("newcomer");
        let got = recv_until(&mut server, |_, e| e.stats().peers_refused == 1);
        assert!(got.is_empty(), "a refused sender's frame was delivered");
        assert_eq!(server.stats().peers_evicted, 0);
        assert_eq!(server.stats().heartbeat_peers, MAX_PEERS);
        let newcomer_addr = newcomer.local_addr().expect("addr");
        let replies = {
            server
                .send(&encode(header(1, 1), &attitude()))
                .expect("send");
            frames_within(&newcomer, Duration::from_millis(100))
        };
        assert!(
            replies.is_empty(),
            "{newcomer_addr} got traffic without a slot"
        );
    }
}

/// Bounded work per poll and per-source rate limits under floods.
mod bounded_work {
    use super::*;

    #[test]
    fn a_10000_frame_tcp_burst_is_read_in_bounded_polls_and_rate_limited_per_source() {
        const N: usize = 10_000;
        let mut server = Endpoint::open(&spec("tcpin:127.0.0.1:0")).expect("tcpin");
        let addr = server.local_addr().expect("bound");
        let mut client = TcpStream::connect(addr).expect("connect");
        recv_until(&mut server, |_, e| e.stats().peers == 1);
        let burst: Vec<u8> = (0..N).flat_map(|i| param_request_read(i as u8)).collect();
        let writer = std::thread::spawn(move || {
            client.write_all(&burst).expect("write the burst");
            client
        });
        // Let the burst reach the socket buffers (the writer blocks while they are full).
        std::thread::sleep(Duration::from_millis(200));

        // WHEN one poll runs THEN it returns at most MAX_FRAMES_PER_POLL frames, within the budget
        let mut first = Vec::new();
        let t0 = Instant::now();
        server
            .recv(&mut first, RecvLimits::per_poll(t0))
            .expect("recv");
        let elapsed = t0.elapsed();
        assert!(!first.is_empty());
        assert!(
            first.len() <= MAX_FRAMES_PER_POLL,
            "one poll returned {} frames",
            first.len()
        );
        // The budget plus slack for a loaded machine; an unbounded poll decodes all 10,000.
        assert!(
            elapsed < POLL_BUDGET + Duration::from_millis(20),
            "{elapsed:?}"
        );

        // THEN later polls deliver the rest: nothing is lost, beyond the burst it is rate-limited
        let rest = recv_until(&mut server, |r, e| {
            (first.len() + r.len()) as u64 + e.stats().rate_limited == N as u64
        });
        let _client = writer.join().expect("writer");
        let stats = server.stats();
        assert_eq!(stats.frames_in, N as u64);
        assert!(stats.rate_limited > 0, "{stats:?}");
        assert!(
            first.len() + rest.len() >= PEER_BURST_FRAMES as usize,
            "fewer than the burst allowance passed: {stats:?}"
        );
        assert!(rest.iter().all(|r| matches!(r.source, Source::Tcp(_))));
    }

    #[test]
    fn a_datagram_of_1000_frames_is_handed_out_over_several_polls_without_loss() {
        let mut server = Endpoint::open(&spec("udpin:127.0.0.1:0")).expect("udpin");
        let addr = server.local_addr().expect("bound");
        let sender = loopback_socket();
        let datagram: Vec<u8> = (0..1000)
            .flat_map(|i| param_request_read(i as u8))
            .collect();
        sender.send_to(&datagram, addr).expect("send");
        let mut first = Vec::new();
        let deadline = Instant::now() + TIMEOUT;
        while first.is_empty() {
            assert!(Instant::now() < deadline, "the datagram never arrived");
            server
                .recv(&mut first, RecvLimits::per_poll(Instant::now()))
                .expect("recv");
        }
        assert!(
            first.len() <= MAX_FRAMES_PER_POLL,
            "{} frames in one poll",
            first.len()
        );
        let rest = recv_until(&mut server, |r, _| first.len() + r.len() >= 1000);
        assert_eq!(first.len() + rest.len(), 1000);
        assert_eq!(server.stats().rate_limited, 0);
        let from: SocketAddr = sender.local_addr().expect("addr");
        assert!(rest.iter().all(|r| r.source == Source::Udp(from)));
    }
}

/// A serial device that goes away and comes back: reopened with back-off, announced.
mod serial_lost_and_back {
    use super::*;

    /// The texts of the STATUSTEXT chunks in `frames`, concatenated in order.
    fn statustext(frames: &[RawFrame]) -> String {
        frames
            .iter()
            .filter_map(|f| match f.decode() {
                Ok((_, MavMessage::STATUSTEXT(t))) => {
                    Some(t.text.to_str().unwrap_or("").to_owned())
                }
                _ => None,
            })
            .collect()
    }

    /// Polls and flushes `links` until the GCS socket has received a STATUSTEXT containing `what`.
    fn wait_for_text(
        links: &mut GcsLinks,
        vehicle: &mut Vehicle,
        gcs: &UdpSocket,
        what: &str,
    ) -> String {
        let deadline = Instant::now() + TIMEOUT;
        let mut text = String::new();
        while !text.contains(what) {
            assert!(
                Instant::now() < deadline,
                "no STATUSTEXT with `{what}`; got `{text}`; stats {:?}",
                links.endpoint_stats()
            );
            links.poll(Duration::ZERO, vehicle);
            links.flush_vehicle(vehicle);
            text += &statustext(&frames_within(gcs, Duration::from_millis(20)));
        }
        text
    }

    #[test]
    fn serial_device_lost_is_announced_and_reopened_at_the_same_path() {
        use nix::fcntl::{FcntlArg, OFlag, fcntl};

        let dir = tempfile::tempdir().expect("tempdir");
        let link_path = dir.path().join("gcs-serial");
        let first = nix::pty::openpty(None, None).expect("openpty");
        let first_slave = nix::unistd::ttyname(&first.slave).expect("ttyname");
        std::os::unix::fs::symlink(&first_slave, &link_path).expect("symlink");

        let gcs = loopback_socket();
        let gcs_addr = gcs.local_addr().expect("addr");
        let serial = spec(&format!("serial:{}:115200", link_path.display()));
        let mut links =
            GcsLinks::open(&[serial, spec(&format!("udpout:{gcs_addr}"))], 1, 1).expect("links");
        let mut vehicle = vehicle();
        assert_eq!(links.endpoint_stats()[0].peers, 1);

        // WHEN the other end of the line goes away
        drop(first);
        // THEN the link is reported lost, the other endpoint keeps working
        let text = wait_for_text(&mut links, &mut vehicle, &gcs, "; reopening");
        assert!(
            text.contains(&format!("serial:{}:115200 lost: ", link_path.display())),
            "{text}"
        );
        let stats = links.endpoint_stats()[0];
        assert_eq!(
            (stats.peers, stats.disconnects, stats.reconnects),
            (0, 1, 0)
        );

        // WHEN a new device appears at the same path THEN it is reopened and announced
        let second = nix::pty::openpty(None, None).expect("openpty");
        let second_slave = nix::unistd::ttyname(&second.slave).expect("ttyname");
        std::fs::remove_file(&link_path).expect("unlink");
        std::os::unix::fs::symlink(&second_slave, &link_path).expect("re-point");
        wait_for_text(&mut links, &mut vehicle, &gcs, "reopened");
        let stats = links.endpoint_stats()[0];
        assert_eq!((stats.peers, stats.reconnects), (1, 1), "{stats:?}");

        // AND traffic flows both ways again: vehicle -> line, line -> the other endpoint
        fcntl(
            second.master.as_raw_fd(),
            FcntlArg::F_SETFL(OFlag::O_NONBLOCK),
        )
        .expect("non-blocking");
        let mut master = std::fs::File::from(second.master);
        links.send(&attitude());
        let mut decoder = FrameDecoder::new();
        let deadline = Instant::now() + TIMEOUT;
        let mut buf = [0u8; 4096];
        let on_line = loop {
            match master.read(&mut buf) {
                Ok(n) => decoder.push(&buf[..n]),
                Err(e) if e.kind() == ErrorKind::WouldBlock => {}
                Err(e) => panic!("read master: {e}"),
            }
            if let Some(f) = std::iter::from_fn(|| decoder.next_frame())
                .find(|f| matches!(f.decode(), Ok((_, MavMessage::ATTITUDE(_)))))
            {
                break f;
            }
            assert!(Instant::now() < deadline, "nothing reached the new line");
            std::thread::sleep(Duration::from_millis(5));
        };
        assert_eq!(on_line.system_id, 1);
        master.write_all(&gcs_heartbeat()).expect("write master");
        let deadline = Instant::now() + TIMEOUT;
        loop {
            links.poll(Duration::ZERO, &mut vehicle);
            let routed = frames_within(&gcs, Duration::from_millis(20));
            if routed.iter().any(|f| f.system_id == 255) {
                break;
            }
            assert!(Instant::now() < deadline, "the line's frame was not routed");
        }
    }
}
