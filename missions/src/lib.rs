//! Missions for the blimp: the mission model, the MAVLink mission protocol as a sans-IO state
//! machine, and (in [`plan`]) QGroundControl `.plan` and WPL files.
//!
//! # Overview
//!
//! - [`RawItem`]: the lossless wire form of one `MISSION_ITEM_INT`, used for storage and
//!   download. Legacy float `MISSION_ITEM`s are converted once, at the boundary.
//! - [`decode_item`] / [`decode_mission`]: raw items to typed [`MissionItem`]s ([`Command`]s with
//!   [`Position`]s and units in their names), or the `MAV_MISSION_RESULT` to refuse them with.
//!   [`decode_fence`] gives a [`Geofence`], [`decode_rally`] the rally points.
//! - [`MissionServer`]: the vehicle side of the mission protocol for mission, fence and rally
//!   plans. It does no I/O and reads no clock (quinn-proto style): feed it messages and `now`,
//!   drain [`MissionServer::poll_transmit`] and [`MissionServer::poll_event`].
//! - [`DecodedPlan`]: an accepted plan, decoded and validated once by [`validate_plan`] when
//!   the server takes it; [`MissionServer::decoded`] hands it to the vehicle, beside the wire
//!   form [`MissionServer::plan`] ([`StoredPlan`]) that downloads and the state directory use.
//! - [`GeoOrigin`]: local NED <-> geodetic conversion (flat earth, room scale).
//!
//! ```
//! use std::time::Duration;
//! use mavlink::MavHeader;
//! use mavlink::dialects::common::{MavMessage, MavMissionType, MISSION_COUNT_DATA};
//! use missions::{MissionServer, MissionType, TransferConfig};
//!
//! let mut server = MissionServer::new(1, 1, TransferConfig::default());
//! let gcs = MavHeader { system_id: 255, component_id: 190, sequence: 0 };
//! let count = MavMessage::MISSION_COUNT(MISSION_COUNT_DATA {
//!     count: 0, target_system: 1, target_component: 1,
//!     mission_type: MavMissionType::MAV_MISSION_TYPE_MISSION, opaque_id: 0,
//! });
//! assert!(server.handle_message(Duration::ZERO, &gcs, &count));
//! let ack = server.poll_transmit().expect("an ACK");
//! assert!(matches!(ack.message, MavMessage::MISSION_ACK(_)));
//! assert!(server.plan(MissionType::Mission).items.is_empty());
//! ```
#![warn(missing_docs)]

mod command;
mod fence;
mod geo;
pub mod plan;
mod raw;
mod server;

pub use command::{AltitudeRef, Command, MissionItem, Position, decode_item, decode_mission};
pub use fence::{
    FenceCircle, FenceKind, FencePoint, FencePolygon, Geofence, decode_fence, decode_rally,
};
pub use geo::GeoOrigin;
pub use raw::{MissionType, MissionTypeAll, RawItem, UnknownEnumValue, mav_cmd, mav_frame};
pub use server::{
    DecodedPlan, Direction, Event, Feasibility, Infeasible, MissionServer, Outgoing, StoredPlan,
    TransferConfig, TransferFailure, check_item, plan_id, validate_plan,
};

/// Re-exported so users name the same `MAV_MISSION_RESULT` type as the errors here.
pub use mavlink::dialects::common::MavMissionResult;
