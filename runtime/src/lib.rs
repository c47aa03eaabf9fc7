//! The running blimp system under the `blimp` commands: configuration, the bridge between the
//! sans-IO vehicle and its links, the lock-step SITL and the wall-clock fly loop, camera
//! sources, the CNN localizer, motion-capture pairing, the paper's experiment, its report and
//! plots, and the gondola emulator loop. The `blimp` binary (the root package: `main.rs` and
//! `cmd/`) parses arguments and calls into this crate.

pub mod bridge;
pub mod camera;
pub mod cnn;
pub mod config;
pub mod emulator;
pub mod experiment;
pub mod flight_log;
pub mod fly;
pub mod localization;
pub mod mocap;
pub mod plot;
pub mod report;
pub mod sitl;
