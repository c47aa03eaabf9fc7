//! The `blimp` subcommands, one file each (named after the subcommand): their arguments and
//! what they run. `main.rs` only parses the command line and dispatches here; the running
//! system they start lives in the library's other modules (bridge, SITL, fly loop, camera, CNN,
//! report).

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::Context;
use link::endpoint::EndpointSpec;

use runtime::config::SecurityConfig;

pub mod ablate;
pub mod adapt;
pub mod average;
pub mod bench;
pub mod dataset;
pub mod eval;
pub mod fly;
pub mod gondola;
pub mod mission;
pub mod observe;
pub mod record;
pub mod serve;
pub mod sim;
pub mod train;

/// MAVLink 2 signing flags (`sim`, `fly`).
#[derive(clap::Args)]
pub struct SigningArgs {
    /// MAVLink 2 signing key: a file holding the 32-byte key as 64 hex characters (keep it
    /// mode 0600; README "Message signing" says how to make one). With a key, every frame sent
    /// is signed and frames received must be signed with it. Overrides [security]
    /// signing_key_file.
    #[arg(long, value_name = "FILE")]
    pub signing_key: Option<PathBuf>,
    /// With a signing key, still accept unsigned frames from this machine (127.0.0.0/8, ::1).
    #[arg(long)]
    pub allow_unsigned_loopback: bool,
}

impl SigningArgs {
    /// The [security] section of the configuration, then the flags; the key file is read
    /// here, so that a bad one stops the bridge before it starts.
    pub fn apply(&self, mut security: SecurityConfig) -> anyhow::Result<SecurityConfig> {
        if let Some(path) = &self.signing_key {
            security.signing_key_file = Some(path.clone());
        }
        security.allow_unsigned_loopback |= self.allow_unsigned_loopback;
        security.signing_key()?;
        Ok(security)
    }
}

/// Zenoh mirror flags (`sim`, `fly`).
#[derive(clap::Args)]
pub struct ZenohArgs {
    /// Zenoh mirror: endpoint to listen on (repeatable; replaces the default
    /// tcp/127.0.0.1:7447; tcp/127.0.0.1:0 picks a free port).
    #[arg(long)]
    pub zenoh_listen: Vec<String>,
    /// Zenoh mirror: endpoint to connect to (repeatable): a zenohd router, an observer.
    #[arg(long)]
    pub zenoh_connect: Vec<String>,
    /// Zenoh mirror: a Zenoh JSON5 configuration file (mode, TLS, ACL, ...); --zenoh-listen
    /// and --zenoh-connect apply on top.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
    /// No Zenoh mirror.
    #[arg(long, conflicts_with_all = ["zenoh_listen", "zenoh_connect", "zenoh_config"])]
    pub no_zenoh: bool,
}

impl ZenohArgs {
    /// The mirror's configuration: the [zenoh] section of the configuration, then the flags.
    pub fn apply(&self, mut zenoh: link::mirror::MirrorConfig) -> link::mirror::MirrorConfig {
        zenoh.enabled &= !self.no_zenoh;
        if self.zenoh_config.is_some() {
            zenoh.config_file = self.zenoh_config.clone();
        }
        zenoh.connect.extend(self.zenoh_connect.iter().cloned());
        if !self.zenoh_listen.is_empty() || self.zenoh_config.is_some() {
            zenoh.listen = self.zenoh_listen.clone();
        }
        zenoh
    }
}

/// The GCS endpoints given, or the defaults (QGroundControl's 14550 and MAVSDK's 14540).
pub fn gcs_endpoints(given: Vec<EndpointSpec>) -> anyhow::Result<Vec<EndpointSpec>> {
    if !given.is_empty() {
        return Ok(given);
    }
    ["udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540"]
        .into_iter()
        .map(|s| s.parse().map_err(anyhow::Error::msg))
        .collect()
}

/// A flag that Ctrl-C sets.
pub fn stop_flag() -> anyhow::Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    ctrlc::set_handler(move || s.store(true, Ordering::Relaxed))
        .context("installing the Ctrl-C handler")?;
    Ok(stop)
}
