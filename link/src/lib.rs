//! All I/O of the blimp bridge around the sans-IO `vehicle` crate (the MAVLink services and the
//! gondola client).
//!
//! - [`endpoint::Endpoint`]: MAVLink over UDP, TCP and serial (non-blocking), with
//!   [`frame::FrameDecoder`] framing; [`router::GcsLinks`] routes between ground stations.
//! - [`signing`]: MAVLink 2 message signing (keys, signer, verifier, the router's policy).
//! - [`tlog`]: the .tlog telemetry log format; [`store`]: the state directory (atomic writes).
#![warn(missing_docs)]

pub mod endpoint;
pub mod frame;
pub mod mirror;
pub mod router;
pub mod signing;
pub mod store;
pub mod tlog;
