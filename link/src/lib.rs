//! All I/O of the blimp bridge, and the MAVLink services around the autopilot.
//!
//! - [`vehicle::Vehicle`]: the autopilot plus the services a ground station relies on
//!   (heartbeat, telemetry, commands, parameters, missions), sans-IO.
//! - [`gondola::GondolaClient`]: the bridge's side of the gondola link, sans-IO.
//! - [`endpoint::Endpoint`]: MAVLink over UDP, TCP and serial (non-blocking), with
//!   [`frame::FrameDecoder`] framing; [`router::GcsLinks`] routes between ground stations.
//! - [`signing`]: MAVLink 2 message signing (keys, signer, verifier, the router's policy).
//! - [`tlog`]: the .tlog telemetry log format; [`store`]: the state directory (atomic writes).
#![warn(missing_docs)]

pub mod endpoint;
pub mod frame;
pub mod gondola;
pub mod mirror;
pub mod router;
pub mod signing;
pub mod store;
pub mod tlog;
pub mod vehicle;
