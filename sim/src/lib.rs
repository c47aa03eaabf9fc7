//! Simulated GT-MAB blimp: the plant, its downward laser and battery, and the gondola
//! microcontroller emulator that speaks the gondola's MAVLink protocol.
//!
//! Brief overview:
//! - [`Plant`]: blimp dynamics in x, y, z and yaw plus the gondola's pitch/roll swing, with added
//!   mass, linear plus quadratic drag, a small buoyancy imbalance, lagged and limited motors,
//!   floor and ceiling, and seeded air currents ([`PlantConfig`], [`WindConfig`]).
//! - [`Laser`]: the downward time-of-flight range finder ([`LaserConfig`]).
//! - [`Battery`]: a 1S LiPo ([`BatteryConfig`]).
//! - [`SimulatedBlimp`]: all of it behind the emulated gondola microcontroller:
//!   `SET_ACTUATOR_CONTROL_TARGET` in; `HEARTBEAT`, `DISTANCE_SENSOR`, `SYS_STATUS`,
//!   `BATTERY_STATUS`, `SCALED_IMU` out; motors off after 0.5 s without a command
//!   ([`GondolaConfig`]).
//!
//! Frames: the room's local NED frame, origin on the floor at the centre of the flight area,
//! z down, height `-z`; yaw 0 along +x, positive clockwise seen from above, in (-pi, pi].
//!
//! The crate does no I/O and reads no clock: time is an argument, the physics runs at the fixed
//! [`PHYSICS_STEP`], and every random number comes from the seed, so the same seed and inputs
//! give bit-identical runs, as fast as the CPU allows.
//!
//! ```
//! use std::time::Duration;
//! use mavlink::dialects::common::{MavMessage, SET_ACTUATOR_CONTROL_TARGET_DATA};
//! use sim::{BlimpState, SimConfig, SimulatedBlimp};
//!
//! let mut gondola = SimulatedBlimp::new(SimConfig::default(), 42, BlimpState::on_floor(0.0, 0.0, 0.0));
//! let mut controls = [0.0; 8];
//! controls[2] = 1.0; // both vertical motors full up
//! controls[3] = 1.0;
//! let header = mavlink::MavHeader { system_id: 1, component_id: 191, sequence: 0 };
//! for _ in 0..100 {
//!     let cmd = MavMessage::SET_ACTUATOR_CONTROL_TARGET(SET_ACTUATOR_CONTROL_TARGET_DATA {
//!         controls,
//!         target_system: 1,
//!         target_component: 158,
//!         ..Default::default()
//!     });
//!     gondola.handle_message(&header, &cmd);
//!     gondola.step(Duration::from_millis(20));
//!     while let Some((_header, _msg)) = gondola.poll_transmit() {
//!         // send it to the base station
//!     }
//! }
//! assert!(gondola.truth().height_m() > 0.3);
//! ```
#![warn(missing_docs)]

mod battery;
mod blimp;
mod config;
mod gondola;
mod laser;
mod plant;
pub mod render;

pub use battery::{Battery, BatteryConfig};
pub use blimp::SimulatedBlimp;
pub use config::{ConfigError, SimConfig};
pub use gondola::{GondolaConfig, GondolaCounters, OUTBOX_CAPACITY};
pub use laser::{Laser, LaserConfig, LaserSample};
pub use plant::{BlimpState, PHYSICS_STEP, Plant, PlantConfig, WindConfig};
