//! The gondola microcontroller emulator on a real link (serial device or UDP), in real time:
//! what `blimp gondola` runs, so a bridge (`blimp fly`) or any MAVLink tool can drive the
//! simulated gondola exactly as it would drive the real one.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::Context;
use link::endpoint::{Endpoint, EndpointSpec};
use link::frame::{RawFrame, encode};

/// Runs the emulator on `spec` until `stop` is set. `tick` is the loop period (the physics
/// itself runs at its fixed step inside).
pub fn run(
    spec: &EndpointSpec,
    config: sim::SimConfig,
    seed: u64,
    stop: &Arc<AtomicBool>,
    tick: Duration,
) -> anyhow::Result<()> {
    let endpoint = Endpoint::open(spec).with_context(|| format!("opening gondola link {spec}"))?;
    run_on(endpoint, config, seed, stop, tick)
}

/// As [`run`], on an endpoint that is already open (tests bind port 0 and read the address).
pub fn run_on(
    mut endpoint: Endpoint,
    config: sim::SimConfig,
    seed: u64,
    stop: &Arc<AtomicBool>,
    tick: Duration,
) -> anyhow::Result<()> {
    config.validate().context("simulator configuration")?;
    let mut gondola = sim::Gondola::new(config, seed, sim::BlimpState::on_floor(0.0, 0.0, 0.0));
    let start = Instant::now();
    let mut frames: Vec<RawFrame> = Vec::new();
    while !stop.load(Ordering::Relaxed) {
        frames.clear();
        if let Err(e) = endpoint.poll_recv(&mut frames) {
            tracing::warn!("gondola link: {e}");
        }
        for f in &frames {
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
            if let Err(e) = endpoint.send(&encode(h, &m)) {
                tracing::warn!("gondola link: {e}");
            }
        }
        std::thread::sleep(tick);
    }
    Ok(())
}
