//! `blimp gondola`: the gondola microcontroller emulator (`runtime::emulator`) on a serial
//! device or UDP, in real time.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use link::endpoint::EndpointSpec;

use super::stop_flag;
use runtime::config::Config;

/// `blimp gondola` arguments.
#[derive(clap::Args)]
pub struct GondolaArgs {
    /// The link: serial:DEVICE:BAUD, udpin:HOST:PORT or udpout:HOST:PORT.
    #[arg(long)]
    pub link: EndpointSpec,
    /// Seed of the emulator's random draws (the plant's wind gusts, the laser's noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// MAVLink 2 signing key file (64 hex characters), the same as the bridge's: frames sent
    /// are signed, frames received must be. Overrides [security] signing_key_file.
    #[arg(long, value_name = "FILE")]
    pub signing_key: Option<PathBuf>,
}

/// Runs `blimp gondola`.
pub fn run(args: GondolaArgs, mut config: Config) -> anyhow::Result<ExitCode> {
    if let Some(path) = args.signing_key {
        config.security.signing_key_file = Some(path);
    }
    let key = config.security.signing_key()?;
    let stop = stop_flag()?;
    println!(
        "gondola emulator on {}{} (Ctrl-C to stop)",
        args.link,
        if key.is_some() { ", signed" } else { "" }
    );
    runtime::emulator::run(
        &args.link,
        config.sim,
        args.seed,
        &stop,
        Duration::from_millis(2),
        key,
    )?;
    Ok(ExitCode::SUCCESS)
}
