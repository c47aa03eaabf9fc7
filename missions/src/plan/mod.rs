//! Mission files: QGroundControl `.plan` JSON and QGC WPL 110 text.
//!
//! Both read into a [`PlanFile`]: the three plans as [`RawItem`]s, numbered from 0 the way this
//! vehicle (like PX4) numbers them: seq 0 is the first real item, home is not an item.
//! Reading checks the file's structure and says exactly what is wrong; whether the items make a
//! flyable plan is checked by [`PlanFile::validate`] (the same check an upload gets).
//!
//! # `.plan` (QGroundControl, `fileType: "Plan"`, version 1, mission version 2)
//!
//! - `SimpleItem`s map one to one; `null` params are NaN (x/y: "not set"). x/y are degrees in
//!   global frames and metres in local frames, as in `MISSION_ITEM`.
//! - `ComplexItem`s of type `survey` and `CorridorScan` contribute the items QGroundControl
//!   generated and stored in `TransectStyleComplexItem.Items`; `StructureScan` stores none and is
//!   refused. On export they become simple items.
//! - `DO_JUMP` param1 in a `.plan` is the target's `doJumpId`; it is turned into the target's
//!   seq on import and back on export (where `doJumpId = seq + 1`, as QGroundControl numbers).
//! - `geoFence` polygons become `NAV_FENCE_POLYGON_VERTEX_INCLUSION/EXCLUSION` items (param1 =
//!   vertex count), circles `NAV_FENCE_CIRCLE_INCLUSION/EXCLUSION` (param1 = radius), in
//!   `MAV_FRAME_GLOBAL`; `rallyPoints` become `NAV_RALLY_POINT` in
//!   `MAV_FRAME_GLOBAL_RELATIVE_ALT` (as MAVSDK's importer does). Both sections are optional.
//!
//! # QGC WPL 110
//!
//! A `QGC WPL 110` header, then one item per line: `seq current frame command p1 p2 p3 p4
//! x/lat y/lon z/alt autocontinue`, tab separated (any whitespace is accepted on input, like
//! pymavlink), x/y as float degrees or metres. Lines starting with `#` and blank lines are
//! skipped. **Line seq 0 is the home position** (Mission Planner, ArduPilot and the MAVLink
//! file-format page all write it so): it becomes [`PlanFile::planned_home`], the remaining
//! lines the mission from seq 0, and `DO_JUMP` targets shift down by one (as QGroundControl does
//! when it talks to a vehicle that does not keep home as item 0). Export does the reverse.

mod qgc;
mod wpl;

use crate::MavMissionResult;
use crate::raw::{MissionType, RawItem};
use crate::server::validate_plan;

/// Why a mission file could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// The text is not JSON at all.
    #[error("not a JSON document: {0}")]
    Json(#[from] serde_json::Error),
    /// `fileType` is not `"Plan"`.
    #[error("fileType is {found}, expected \"Plan\"")]
    WrongFileType {
        /// What the file says (JSON text).
        found: String,
    },
    /// A section's `version` is not the one this reader knows.
    #[error("{section} version {found} is not supported (expected {expected})")]
    UnsupportedVersion {
        /// `plan`, `mission`, `geoFence` or `rallyPoints`.
        section: &'static str,
        /// What the file says (JSON text).
        found: String,
        /// The supported version.
        expected: u32,
    },
    /// A required field is absent.
    #[error("missing field {path}")]
    MissingField {
        /// Where, e.g. `mission.items[2].params`.
        path: String,
    },
    /// A field has the wrong type or an out-of-range value.
    #[error("field {path} must be {expected}, found {found}")]
    InvalidField {
        /// The field's path in the file, e.g. `mission.items[2].params`.
        path: String,
        /// What it should be.
        expected: &'static str,
        /// What it is (JSON text).
        found: String,
    },
    /// A mission item `type` or `complexItemType` this reader cannot expand.
    #[error(
        "{path}: item type {kind} is not supported (SimpleItem, or ComplexItem survey/CorridorScan)"
    )]
    UnsupportedItem {
        /// The field's path in the file, e.g. `mission.items[2].params`.
        path: String,
        /// The type found.
        kind: String,
    },
    /// A `DO_JUMP` names a `doJumpId` that no item has.
    #[error("{path}: DO_JUMP to doJumpId {target}, which no item has")]
    DoJumpTarget {
        /// The field's path in the file, e.g. `mission.items[2].params`.
        path: String,
        /// The missing id.
        target: f32,
    },
    /// A WPL `DO_JUMP` to an item the file does not have.
    #[error("line {line}: DO_JUMP to item {target}, which the file does not have")]
    WplJumpTarget {
        /// Line number, from 1.
        line: usize,
        /// The target item (WPL numbering, home = 0).
        target: f32,
    },
    /// More items than a plan can hold (65535).
    #[error("{section} has {count} items, more than a MAVLink plan can hold")]
    TooManyItems {
        /// Which plan.
        section: &'static str,
        /// How many.
        count: usize,
    },
    /// Fence items that a `.plan` `geoFence` cannot express (it only knows whole polygons and
    /// circles).
    #[error("fence item {seq} cannot be written to a .plan: {result:?}")]
    FenceNotRepresentable {
        /// The offending item.
        seq: u16,
        /// What is wrong with it, as a mission result.
        result: MavMissionResult,
    },
    /// A WPL file that does not start with `QGC WPL 110`.
    #[error("line {line}: expected the header \"QGC WPL 110\", found {found:?}")]
    WplHeader {
        /// 1-based line number.
        line: usize,
        /// The line.
        found: String,
    },
    /// A WPL line without exactly 12 fields.
    #[error("line {line}: expected 12 fields, found {found}")]
    WplFieldCount {
        /// 1-based line number.
        line: usize,
        /// How many there were.
        found: usize,
    },
    /// A WPL field that does not parse.
    #[error("line {line}, field {field} ({name}): {value:?} is not {expected}")]
    WplField {
        /// 1-based line number.
        line: usize,
        /// 1-based field number.
        field: usize,
        /// The field's name.
        name: &'static str,
        /// The text found.
        value: String,
        /// What it should be.
        expected: &'static str,
    },
    /// WPL sequence numbers must count up from 0.
    #[error("line {line}: sequence number {found}, expected {expected}")]
    WplSequence {
        /// 1-based line number.
        line: usize,
        /// The seq that should come next.
        expected: u16,
        /// The seq found.
        found: u16,
    },
    /// A WPL `DO_JUMP` to the home line (seq 0), which is not part of the mission.
    #[error("line {line}: DO_JUMP to seq 0, the home position")]
    WplJumpToHome {
        /// 1-based line number.
        line: usize,
    },
}

/// The three plans of a mission file, plus the planned home position.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlanFile {
    /// `MissionType::Mission` items, seq from 0.
    pub mission: Vec<RawItem>,
    /// `MissionType::Fence` items, seq from 0.
    pub fence: Vec<RawItem>,
    /// `MissionType::Rally` items, seq from 0.
    pub rally: Vec<RawItem>,
    /// `(lat_deg, lon_deg, alt_amsl_m)` of home, if the file has one.
    pub planned_home: Option<(f64, f64, f64)>,
}

fn seq_of(index: usize, section: &'static str) -> Result<u16, PlanError> {
    u16::try_from(index).map_err(|_| PlanError::TooManyItems {
        section,
        count: index + 1,
    })
}

impl PlanFile {
    /// Read either format: QGC WPL if the text starts with `QGC WPL`, `.plan` JSON otherwise.
    pub fn parse(text: &str) -> Result<Self, PlanError> {
        if text.trim_start().starts_with("QGC WPL") {
            Self::from_wpl(text)
        } else {
            Self::from_qgc_json(text)
        }
    }

    /// Check the three plans as an upload would be checked: the first error as
    /// `(plan, seq, result)`.
    pub fn validate(&self) -> Result<(), (MissionType, u16, MavMissionResult)> {
        for (t, items) in [
            (MissionType::Mission, &self.mission),
            (MissionType::Fence, &self.fence),
            (MissionType::Rally, &self.rally),
        ] {
            validate_plan(t, items).map_err(|(seq, r)| (t, seq, r))?;
        }
        Ok(())
    }
}
