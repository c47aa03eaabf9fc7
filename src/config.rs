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
//! ```

use std::path::Path;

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
