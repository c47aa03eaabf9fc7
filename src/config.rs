//! The configuration file: one TOML file with a section per crate. Every section and field
//! is optional and has a documented default; unknown fields are errors.
//!
//! ```toml
//! [vehicle]        # link::vehicle::VehicleConfig: system_id, component_id, origin
//! [settings]       # parameters: [settings.autopilot.*], [settings.failsafe], pose_rate_hz
//! [sim]            # sim::SimConfig: plant, laser, wind, gondola, battery
//! [localization]   # truth-localization noise
//! [estimator]      # autopilot::EstimatorConfig
//! [zenoh]          # link::mirror::MirrorConfig: mode, listen, connect, namespace, ...
//! [security]       # SecurityConfig: signing_key_file, allow_unsigned_loopback
//! ```

use std::path::{Path, PathBuf};

use anyhow::Context;
use autopilot::EstimatorConfig;
use link::vehicle::VehicleConfig;
use link::vehicle::params::Settings;
use serde::{Deserialize, Serialize};

use crate::localization::TruthNoise;

/// The whole configuration.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Vehicle identity and origin.
    pub vehicle: VehicleConfig,
    /// Parameter-backed settings (gains, limits, failsafes).
    pub settings: Settings,
    /// The simulator.
    pub sim: sim::SimConfig,
    /// Noise of the `truth` localization source.
    pub localization: TruthNoise,
    /// The pose filter.
    pub estimator: EstimatorConfig,
    /// The Zenoh telemetry mirror (`blimp sim`; CLI flags apply on top).
    pub zenoh: link::mirror::MirrorConfig,
    /// MAVLink 2 message signing (`--signing-key` and `--allow-unsigned-loopback` apply on top).
    pub security: SecurityConfig,
}

/// The `[security]` section: MAVLink 2 message signing.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SecurityConfig {
    /// A file holding the 32-byte signing key as 64 hex characters (mode 0600). Default: none,
    /// signing off unless SETUP_SIGNING set a key in the state directory.
    pub signing_key_file: Option<PathBuf>,
    /// With a key, still accept unsigned frames from this machine (127.0.0.0/8, ::1).
    /// Default: false.
    pub allow_unsigned_loopback: bool,
}

impl SecurityConfig {
    /// Reads the key file, if one is configured (a file others can read is logged as a
    /// warning).
    pub fn signing_options(&self) -> anyhow::Result<link::signing::SigningOptions> {
        Ok(link::signing::SigningOptions {
            key: self.signing_key()?,
            allow_unsigned_loopback: self.allow_unsigned_loopback,
        })
    }

    /// The key of `signing_key_file`, `None` without one.
    pub fn signing_key(&self) -> anyhow::Result<Option<link::signing::SigningKey>> {
        let Some(path) = &self.signing_key_file else {
            return Ok(None);
        };
        let file = link::signing::SigningKey::load(path)?;
        if let Some(w) = &file.warning {
            tracing::warn!("{w}");
        }
        Ok(Some(file.key))
    }
}

impl Config {
    /// Loads a file; `None` gives the defaults.
    pub fn load(path: Option<&Path>) -> anyhow::Result<Self> {
        let Some(path) = path else {
            return Ok(Self::default());
        };
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("reading config {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("parsing config {}", path.display()))
    }
}
