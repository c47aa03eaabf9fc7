//! The gondola microcontroller emulator on a real link (serial device or UDP), in real time:
//! what `blimp gondola` runs, so a bridge (`blimp fly`) or any MAVLink tool can drive the
//! simulated gondola exactly as it would drive the real one.
//!
//! With a signing key (`blimp gondola --signing-key FILE`, the same key as `blimp fly`'s), every
//! frame it sends is signed and only frames signed with the key reach the simulated gondola:
//! an unsigned or forged motor command changes nothing.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use link::endpoint::{Endpoint, EndpointSpec};
use link::frame::{RawFrame, encode};
use link::signing::{Session, SigningKey};

/// The link id the emulator signs with.
const LINK_ID: u8 = 0;

/// Runs the emulator on `spec` until `stop` is set. `tick` is the loop period (the physics
/// itself runs at its fixed step inside). With `key`, the link is signed.
pub fn run(
    spec: &EndpointSpec,
    config: sim::SimConfig,
    seed: u64,
    stop: &Arc<AtomicBool>,
    tick: Duration,
    key: Option<SigningKey>,
) -> anyhow::Result<()> {
    let endpoint = Endpoint::open(spec).with_context(|| format!("opening gondola link {spec}"))?;
    run_on(endpoint, config, seed, stop, tick, key)
}

/// As [`run`], on any byte stream (for example the master side of a pseudo-terminal whose
/// slave the bridge opens as `serial:`). Reads must not block: set the stream non-blocking.
pub fn run_stream<S: std::io::Read + std::io::Write>(
    stream: S,
    config: sim::SimConfig,
    seed: u64,
    stop: &Arc<AtomicBool>,
    tick: Duration,
    key: Option<SigningKey>,
) -> anyhow::Result<()> {
    let stream = std::cell::RefCell::new(stream);
    let mut decoder = link::frame::FrameDecoder::new();
    let mut buf = [0u8; 4096];
    let recv = |frames: &mut Vec<RawFrame>| {
        loop {
            match stream.borrow_mut().read(&mut buf) {
                Ok(0) => break,
                Ok(n) => decoder.push(&buf[..n]),
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                // WouldBlock: nothing more now; EIO on a pty master: the slave is not open.
                Err(e) => {
                    if e.kind() != std::io::ErrorKind::WouldBlock {
                        tracing::debug!("gondola stream: {e}");
                    }
                    break;
                }
            }
        }
        while let Some(f) = decoder.next_frame() {
            frames.push(f);
        }
    };
    let send = |bytes: &[u8]| {
        if let Err(e) = stream.borrow_mut().write_all(bytes) {
            tracing::debug!("gondola stream: {e}");
        }
    };
    run_loop(config, seed, stop, tick, key, recv, send)
}

/// As [`run`], on an endpoint that is already open (tests bind port 0 and read the address).
pub fn run_on(
    endpoint: Endpoint,
    config: sim::SimConfig,
    seed: u64,
    stop: &Arc<AtomicBool>,
    tick: Duration,
    key: Option<SigningKey>,
) -> anyhow::Result<()> {
    let endpoint = std::cell::RefCell::new(endpoint);
    let recv = |frames: &mut Vec<RawFrame>| {
        if let Err(e) = endpoint.borrow_mut().poll_recv(frames) {
            tracing::warn!("gondola link: {e}");
        }
    };
    let send = |bytes: &[u8]| {
        if let Err(e) = endpoint.borrow_mut().send(bytes) {
            tracing::warn!("gondola link: {e}");
        }
    };
    run_loop(config, seed, stop, tick, key, recv, send)
}

/// The emulator loop in real time: frames in, physics to the wall clock, reports out.
fn run_loop(
    config: sim::SimConfig,
    seed: u64,
    stop: &Arc<AtomicBool>,
    tick: Duration,
    key: Option<SigningKey>,
    mut recv: impl FnMut(&mut Vec<RawFrame>),
    mut send: impl FnMut(&[u8]),
) -> anyhow::Result<()> {
    config.validate().context("simulator configuration")?;
    let mut gondola =
        sim::SimulatedBlimp::new(config, seed, sim::BlimpState::on_floor(0.0, 0.0, 0.0));
    let mut signing = key.map(|k| Session::new(k, LINK_ID, 0));
    let start = Instant::now();
    let mut frames: Vec<RawFrame> = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        frames.clear();
        recv(&mut frames);
        for f in &frames {
            if let Some(s) = &mut signing
                && let Err(why) = s.verify(f, link::signing::unix_now())
            {
                tracing::debug!("gondola link: frame {} rejected: {why}", f.message_id);
                continue;
            }
            match f.decode() {
                Ok((h, m)) => gondola.handle_message(&h, &m),
                Err(e) => tracing::debug!("gondola link: undecodable frame: {e}"),
            }
        }
        let target = start.elapsed();
        if target > gondola.now() {
            gondola.step(target - gondola.now());
        }
        while let Some((h, m)) = gondola.poll_transmit() {
            let bytes = encode(h, &m);
            match &mut signing {
                None => send(&bytes),
                Some(s) => match s.sign(&bytes, link::signing::unix_now()) {
                    Ok(signed) => send(&signed),
                    Err(e) => tracing::error!("gondola link: {e}"),
                },
            }
        }
        std::thread::sleep(tick);
    }
    if let Some(s) = &signing {
        let v = s.stats();
        if v.rejected() > 0 {
            tracing::warn!(
                "gondola link: {} frames rejected (unsigned {}, bad signature {}, replayed {})",
                v.rejected(),
                v.unsigned,
                v.bad_signature,
                v.replayed + v.stale + v.too_far_ahead
            );
        }
    }
    Ok(())
}
