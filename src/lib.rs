//! The blimp bridge's composition root: configuration, localization sources, the
//! software-in-the-loop wiring, the paper's experiment and its report. The `blimp` binary is a
//! thin CLI over this library.

pub mod adapt;
pub mod bench;
pub mod bridge;
pub mod camera;
pub mod cnn;
pub mod config;
pub mod dataset_cmd;
pub mod emulator;
pub mod experiment;
pub mod fly;
pub mod localization;
pub mod mission_cmd;
pub mod observe;
pub mod plot;
pub mod record;
pub mod report;
pub mod sitl;
pub mod train_cmd;
