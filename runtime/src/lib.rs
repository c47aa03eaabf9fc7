//! The running blimp system under the `blimp` commands: configuration, the bridge between the
//! sans-IO vehicle and its links, its two schedulers that take `now` (the lock-step SITL,
//! [`sitl`], and the wall-clock fly loop, [`fly::FlyLoop`]), camera sources and the one camera
//! thread ([`camera`]), the CNN step from frame to fix ([`cnn`]), motion-capture pairing, the
//! paper's experiment, its flight log, report and plots, and the gondola emulator loop. The `blimp` binary (the root package: `main.rs` and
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
