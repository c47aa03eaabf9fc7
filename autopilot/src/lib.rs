//! Pure control for a miniature indoor blimp (GT-MAB): the paper's three PID controllers
//! (distance -> forward force, height -> vertical force, heading -> yaw torque), the motor
//! mixer, the waypoint navigator and the flight modes.
//!
//! No I/O and no clock: time comes in as an argument to every update, so the whole crate is
//! deterministic and tests in milliseconds.
//!
//! - [`Autopilot`]: modes, arming, mission execution; one [`Autopilot::update`] per control step
//!   turns a [`PoseEstimate`] into four motor commands.
//! - [`Pid`], [`mix`], [`Navigator`]: the pieces, usable on their own.
//! - [`AutopilotConfig`]: every gain and limit, serde/TOML, with defaults that fly the
//!   simulated blimp.
//!
//! ```
//! use std::time::Duration;
//! use autopilot::{Autopilot, AutopilotConfig, PoseEstimate, Step};
//!
//! let mut ap = Autopilot::new(AutopilotConfig::default());
//! ap.set_mission(vec![Step::Takeoff { seq: 0, height_m: 1.8 }]);
//! let pose = PoseEstimate::default(); // on the floor at the origin
//! ap.arm(&pose);
//! ap.start_mission(None).unwrap();
//! let out = ap.update(Duration::from_millis(33), &pose);
//! assert!(out.controls[2] > 0.0, "vertical motors push up to climb");
//! ```
#![warn(missing_docs)]

mod angle;
mod config;
mod controller;
mod estimator;
mod guidance;
mod mixer;
mod navigator;
mod pid;

pub use angle::{bearing_rad, horizontal_distance_m, wrap_pi};
pub use config::{AutopilotConfig, GuidanceConfig, Steering};
pub use controller::{Autopilot, ControlOutput, Event, Mode, PoseEstimate, Refusal};
pub use estimator::{Estimator, EstimatorConfig, Measurement};
pub use guidance::{Leg, distance_to_path_m};
pub use mixer::{MixerConfig, MixerOutput, ThrustCurve, Wrench, mix};
pub use navigator::{NavEvent, NavPose, NavSettings, Navigator, Step, Target};
pub use pid::{Pid, PidConfig, PidOutput, Saturation};
