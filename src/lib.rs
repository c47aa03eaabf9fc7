//! The blimp bridge's library: the running system (configuration, the bridge between the
//! vehicle and its links, the lock-step SITL and the wall-clock fly loop, camera sources, the
//! CNN localizer, motion-capture pairing, the paper's experiment, its report and plots) and the
//! subcommands of the `blimp` binary (`cmd`, one file each), which is a thin parser over them.

pub mod bridge;
pub mod camera;
pub mod cmd;
pub mod cnn;
pub mod config;
pub mod emulator;
pub mod experiment;
pub mod fly;
pub mod localization;
pub mod mocap;
pub mod plot;
pub mod report;
pub mod sitl;
