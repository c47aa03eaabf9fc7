//! Angle helpers (radians, NED), written once in [`geometry`] and re-exported here so
//! `autopilot::wrap_pi` and friends keep working.

pub use geometry::{bearing_rad, horizontal_distance_m, wrap_pi};
