//! The gondola emulator on real links, driven by the bridge's gondola client: over UDP, and
//! over a serial device through a pseudo-terminal pair.

use std::os::fd::AsRawFd;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use link::endpoint::{Endpoint, EndpointSpec};
use link::frame::{FrameDecoder, encode};
use mavlink::MavHeader;
use mavlink::dialects::common::MavMessage;
use vehicle::gondola::{GondolaClient, GondolaLinkConfig};

const BRIDGE: MavHeader = MavHeader {
    system_id: 1,
    component_id: 1,
    sequence: 0,
};

/// Counts of what the bridge heard, and the highest laser height seen.
#[derive(Default, Debug)]
struct Heard {
    heartbeats: u32,
    ranges: u32,
    batteries: u32,
    max_height_m: f64,
}

fn handle(
    client: &mut GondolaClient,
    heard: &mut Heard,
    now: Duration,
    frame: &link::frame::RawFrame,
) {
    let Ok((h, m)) = frame.decode() else { return };
    client.handle_message(now, &h, &m);
    match m {
        MavMessage::HEARTBEAT(_) => heard.heartbeats += 1,
        MavMessage::DISTANCE_SENSOR(_) => heard.ranges += 1,
        MavMessage::BATTERY_STATUS(_) => heard.batteries += 1,
        _ => {}
    }
    if let Some(hm) = client.laser_height_m(now) {
        heard.max_height_m = heard.max_height_m.max(hm);
    }
}

#[test]
fn emulator_over_udp_climbs_on_command_and_reports_at_its_rates() {
    let gondola_end = Endpoint::open(&"udpin:127.0.0.1:0".parse().expect("spec")).expect("bind");
    let addr = gondola_end.local_addr().expect("addr");
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let emu = std::thread::spawn(move || {
        runtime::emulator::run_on(
            gondola_end,
            sim::SimConfig::default(),
            5,
            &s,
            Duration::from_millis(1),
            None,
        )
    });
    let spec: EndpointSpec = format!("udpout:{addr}").parse().expect("spec");
    let mut bridge = Endpoint::open(&spec).expect("bridge");
    let mut client = GondolaClient::new(GondolaLinkConfig::default());
    let mut heard = Heard::default();
    let start = Instant::now();
    let mut frames = Vec::new();
    let mut next_cmd = Duration::ZERO;
    // Two seconds of full climb at 20 Hz commands.
    while start.elapsed() < Duration::from_secs(2) {
        let now = start.elapsed();
        if now >= next_cmd {
            let cmd = client.command(now, [0.0, 0.0, 1.0, 1.0]);
            bridge.send(&encode(BRIDGE, &cmd)).expect("send");
            next_cmd += Duration::from_millis(50);
        }
        frames.clear();
        bridge.poll_recv(&mut frames).expect("recv");
        for f in &frames {
            handle(&mut client, &mut heard, now, f);
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    stop.store(true, Ordering::Relaxed);
    emu.join().expect("join").expect("emulator");
    assert!(heard.heartbeats >= 1, "{heard:?}");
    assert!(
        heard.ranges >= 60,
        "DISTANCE_SENSOR must come at >= 30 Hz: {heard:?}"
    );
    assert!(heard.batteries >= 1, "{heard:?}");
    assert!(
        heard.max_height_m > 0.2,
        "full up for 2 s must lift the blimp: {heard:?}"
    );
    assert_eq!(client.gondola_id(), Some((1, 158)));
}

#[test]
fn emulator_over_a_serial_pty_stops_motors_without_commands() {
    let pty = nix::pty::openpty(None, None).expect("openpty");
    let slave_path = nix::unistd::ttyname(&pty.slave).expect("ttyname");
    // Raw mode on the slave so the line discipline does not eat MAVLink bytes.
    let mut t = nix::sys::termios::tcgetattr(&pty.slave).expect("tcgetattr");
    nix::sys::termios::cfmakeraw(&mut t);
    nix::sys::termios::tcsetattr(&pty.slave, nix::sys::termios::SetArg::TCSANOW, &t)
        .expect("tcsetattr");
    let spec: EndpointSpec = format!("serial:{}:115200", slave_path.display())
        .parse()
        .expect("spec");
    let gondola_end = Endpoint::open(&spec).expect("open serial");
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let emu = std::thread::spawn(move || {
        runtime::emulator::run_on(
            gondola_end,
            sim::SimConfig::default(),
            9,
            &s,
            Duration::from_millis(1),
            None,
        )
    });
    // The bridge side is the pty master.
    let master = pty.master;
    nix::fcntl::fcntl(
        master.as_raw_fd(),
        nix::fcntl::FcntlArg::F_SETFL(nix::fcntl::OFlag::O_NONBLOCK),
    )
    .expect("nonblock");
    let mut dec = FrameDecoder::new();
    let mut client = GondolaClient::new(GondolaLinkConfig::default());
    let mut heard = Heard::default();
    let start = Instant::now();
    let mut buf = [0u8; 4096];
    let mut next_cmd = Duration::ZERO;
    let mut current_while_commanded = None;
    let mut current_at_end = None;
    while start.elapsed() < Duration::from_millis(4600) {
        let now = start.elapsed();
        // Climb for 2.5 s, then go silent: the gondola must stop its motors 0.5 s later, which
        // shows in the battery current it reports (BATTERY_STATUS, 1 Hz).
        if now < Duration::from_millis(2500) && now >= next_cmd {
            let bytes = encode(BRIDGE, &client.command(now, [0.0, 0.0, 1.0, 1.0]));
            let _ = nix::unistd::write(&master, &bytes);
            next_cmd += Duration::from_millis(50);
        }
        match nix::unistd::read(master.as_raw_fd(), &mut buf) {
            Ok(n) if n > 0 => dec.push(&buf[..n]),
            _ => {}
        }
        while let Some(f) = dec.next_frame() {
            handle(&mut client, &mut heard, now, &f);
        }
        if now < Duration::from_millis(2500) {
            current_while_commanded = client.battery().current_a.or(current_while_commanded);
        }
        if now > Duration::from_millis(4200) {
            current_at_end = client.battery().current_a;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    stop.store(true, Ordering::Relaxed);
    emu.join().expect("join").expect("emulator");
    assert!(heard.ranges >= 100, "{heard:?}");
    assert!(heard.heartbeats >= 3, "{heard:?}");
    assert!(heard.max_height_m > 0.3, "{heard:?}");
    let (busy, idle) = (
        current_while_commanded.expect("battery while commanded"),
        current_at_end.expect("battery at the end"),
    );
    assert!(
        busy > 0.3,
        "both vertical motors at full draw current: {busy} A"
    );
    assert!(
        idle < 0.15,
        "motors must be off after the 0.5 s command timeout: {busy} A -> {idle} A"
    );
}

/// Drives the emulator (signing with `key`) over UDP for `seconds` at full climb, the
/// commands signed with `command_key` (`None`: unsigned). Returns what the bridge side heard
/// (only frames that verify with `key`) and how many frames failed to verify.
fn climb_against_signed_emulator(
    key: &link::signing::SigningKey,
    command_key: Option<&link::signing::SigningKey>,
    seconds: f64,
) -> (Heard, u64) {
    use link::signing::{Session, unix_now};
    let gondola_end = Endpoint::open(&"udpin:127.0.0.1:0".parse().expect("spec")).expect("bind");
    let addr = gondola_end.local_addr().expect("addr");
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    let emulator_key = key.clone();
    let emu = std::thread::spawn(move || {
        runtime::emulator::run_on(
            gondola_end,
            sim::SimConfig::default(),
            5,
            &s,
            Duration::from_millis(1),
            Some(emulator_key),
        )
    });
    let spec: EndpointSpec = format!("udpout:{addr}").parse().expect("spec");
    let mut bridge = Endpoint::open(&spec).expect("bridge");
    let mut verify = Session::new(key.clone(), 1, 0);
    let mut sign = command_key.map(|k| Session::new(k.clone(), 1, 0));
    let mut client = GondolaClient::new(GondolaLinkConfig::default());
    let mut heard = Heard::default();
    let start = Instant::now();
    let mut frames = Vec::new();
    let mut next_cmd = Duration::ZERO;
    while start.elapsed().as_secs_f64() < seconds {
        let now = start.elapsed();
        if now >= next_cmd {
            let cmd = encode(BRIDGE, &client.command(now, [0.0, 0.0, 1.0, 1.0]));
            let cmd = match &mut sign {
                Some(s) => s.sign(&cmd, unix_now()).expect("sign"),
                None => cmd,
            };
            bridge.send(&cmd).expect("send");
            next_cmd += Duration::from_millis(50);
        }
        frames.clear();
        bridge.poll_recv(&mut frames).expect("recv");
        for f in &frames {
            if verify.verify(f, unix_now()).is_ok() {
                handle(&mut client, &mut heard, now, f);
            }
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    stop.store(true, Ordering::Relaxed);
    emu.join().expect("join").expect("emulator");
    (heard, verify.stats().rejected())
}

#[test]
fn a_signed_emulator_obeys_only_signed_commands_and_signs_its_reports() {
    let key = link::signing::SigningKey::from_passphrase("gondola link");
    let (heard, rejected) = climb_against_signed_emulator(&key, Some(&key), 2.0);
    assert_eq!(rejected, 0, "every report verifies with the key");
    assert!(heard.ranges >= 60, "{heard:?}");
    assert!(
        heard.max_height_m > 0.2,
        "signed commands lift it: {heard:?}"
    );
    for bad in [
        None,
        Some(link::signing::SigningKey::from_passphrase("other")),
    ] {
        let (heard, _) = climb_against_signed_emulator(&key, bad.as_ref(), 2.0);
        assert!(heard.ranges >= 60, "{heard:?}");
        assert!(
            heard.max_height_m < 0.05,
            "unsigned or wrongly signed commands moved the motors ({bad:?}): {heard:?}"
        );
    }
}
