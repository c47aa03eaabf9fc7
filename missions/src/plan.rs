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

use serde_json::{Map, Value, json};

use crate::command::cmd;
use crate::fence::{FenceKind, FencePoint, decode_fence};
use crate::geo::GeoOrigin;
use crate::raw::{FRAME_MISSION, MissionType, RawItem, is_global_frame, xy_from_wire, xy_to_wire};
use crate::server::validate_plan;
use crate::{MavMissionResult, Position};

/// The `MAV_AUTOPILOT_GENERIC` and `MAV_TYPE_AIRSHIP` numbers written into exported plans.
const FIRMWARE_TYPE_GENERIC: u64 = 0;
const VEHICLE_TYPE_AIRSHIP: u64 = 7;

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

// ---------------------------------------------------------------- JSON helpers

fn text(v: &Value) -> String {
    v.to_string()
}

fn field<'a>(obj: &'a Value, path: &str, key: &str) -> Result<&'a Value, PlanError> {
    obj.get(key).ok_or_else(|| PlanError::MissingField {
        path: join(path, key),
    })
}

fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

fn invalid(path: String, expected: &'static str, found: &Value) -> PlanError {
    PlanError::InvalidField {
        path,
        expected,
        found: text(found),
    }
}

fn array<'a>(v: &'a Value, path: &str) -> Result<&'a Vec<Value>, PlanError> {
    v.as_array()
        .ok_or_else(|| invalid(path.to_string(), "an array", v))
}

fn number(v: &Value, path: &str) -> Result<f64, PlanError> {
    v.as_f64()
        .ok_or_else(|| invalid(path.to_string(), "a number", v))
}

/// A number or `null` (read as NaN).
fn number_or_null(v: &Value, path: &str) -> Result<f64, PlanError> {
    if v.is_null() {
        Ok(f64::NAN)
    } else {
        number(v, path)
    }
}

fn integer<T: TryFrom<u64>>(v: &Value, path: &str, expected: &'static str) -> Result<T, PlanError> {
    v.as_u64()
        .and_then(|n| T::try_from(n).ok())
        .ok_or_else(|| invalid(path.to_string(), expected, v))
}

fn boolean(v: &Value, path: &str) -> Result<bool, PlanError> {
    v.as_bool()
        .ok_or_else(|| invalid(path.to_string(), "true or false", v))
}

fn check_version(
    obj: &Value,
    path: &str,
    section: &'static str,
    expected: u32,
) -> Result<(), PlanError> {
    let v = field(obj, path, "version")?;
    if v.as_u64() == Some(u64::from(expected)) {
        Ok(())
    } else {
        Err(PlanError::UnsupportedVersion {
            section,
            found: text(v),
            expected,
        })
    }
}

/// `[lat, lon]` or `[lat, lon, alt]` (with `n` entries).
fn coords(v: &Value, path: &str, n: usize) -> Result<Vec<f64>, PlanError> {
    let a = array(v, path)?;
    if a.len() != n {
        return Err(invalid(
            path.to_string(),
            if n == 2 {
                "[latitude, longitude]"
            } else {
                "[latitude, longitude, altitude]"
            },
            v,
        ));
    }
    a.iter()
        .enumerate()
        .map(|(i, x)| number(x, &format!("{path}[{i}]")))
        .collect()
}

fn seq_of(index: usize, section: &'static str) -> Result<u16, PlanError> {
    u16::try_from(index).map_err(|_| PlanError::TooManyItems {
        section,
        count: index + 1,
    })
}

fn json_f32(v: f32) -> Value {
    if v.is_nan() {
        Value::Null
    } else {
        json!(f64::from(v))
    }
}

fn json_f64(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

// ---------------------------------------------------------------- .plan import

/// A mission item read from a `.plan`, before DO_JUMP targets are resolved.
struct Pending {
    item: RawItem,
    do_jump_id: Option<u64>,
    path: String,
}

fn simple_item(v: &Value, path: &str) -> Result<Pending, PlanError> {
    let command: u16 = integer(
        field(v, path, "command")?,
        &join(path, "command"),
        "a MAV_CMD number (0..65535)",
    )?;
    let frame: u8 = integer(
        field(v, path, "frame")?,
        &join(path, "frame"),
        "a MAV_FRAME number (0..255)",
    )?;
    let autocontinue = boolean(field(v, path, "autoContinue")?, &join(path, "autoContinue"))?;
    let params_path = join(path, "params");
    let params_v = field(v, path, "params")?;
    let params = array(params_v, &params_path)?;
    if params.len() != 7 {
        return Err(invalid(
            params_path,
            "an array of 7 numbers or nulls",
            params_v,
        ));
    }
    let p: Vec<f64> = params
        .iter()
        .enumerate()
        .map(|(i, x)| number_or_null(x, &format!("{params_path}[{i}]")))
        .collect::<Result<_, _>>()?;
    let do_jump_id = match v.get("doJumpId") {
        None | Some(Value::Null) => None,
        Some(id) => Some(integer::<u64>(
            id,
            &join(path, "doJumpId"),
            "a positive integer",
        )?),
    };
    Ok(Pending {
        item: RawItem {
            seq: 0,
            frame,
            command,
            current: false,
            autocontinue,
            params: [p[0] as f32, p[1] as f32, p[2] as f32, p[3] as f32],
            x: xy_to_wire(frame, p[4]),
            y: xy_to_wire(frame, p[5]),
            z: p[6] as f32,
            mission_type: MissionType::Mission,
        },
        do_jump_id,
        path: path.to_string(),
    })
}

fn mission_items(mission: &Value) -> Result<Vec<Pending>, PlanError> {
    let items_v = field(mission, "mission", "items")?;
    let items = array(items_v, "mission.items")?;
    let mut out = Vec::new();
    for (i, v) in items.iter().enumerate() {
        let path = format!("mission.items[{i}]");
        let kind = field(v, &path, "type")?;
        match kind.as_str() {
            Some("SimpleItem") => out.push(simple_item(v, &path)?),
            Some("ComplexItem") => {
                let ctype = field(v, &path, "complexItemType")?;
                if !matches!(ctype.as_str(), Some("survey" | "CorridorScan")) {
                    return Err(PlanError::UnsupportedItem {
                        path: join(&path, "complexItemType"),
                        kind: text(ctype),
                    });
                }
                let tpath = join(&path, "TransectStyleComplexItem");
                let transect = field(v, &path, "TransectStyleComplexItem")?;
                let sub_path = join(&tpath, "Items");
                let subs = array(field(transect, &tpath, "Items")?, &sub_path)?;
                for (j, sub) in subs.iter().enumerate() {
                    let spath = format!("{sub_path}[{j}]");
                    match field(sub, &spath, "type")?.as_str() {
                        Some("SimpleItem") => out.push(simple_item(sub, &spath)?),
                        _ => {
                            return Err(PlanError::UnsupportedItem {
                                path: join(&spath, "type"),
                                kind: text(&sub["type"]),
                            });
                        }
                    }
                }
            }
            _ => {
                return Err(PlanError::UnsupportedItem {
                    path: join(&path, "type"),
                    kind: text(kind),
                });
            }
        }
    }
    Ok(out)
}

fn resolve_jumps(pending: Vec<Pending>) -> Result<Vec<RawItem>, PlanError> {
    let ids: Vec<Option<u64>> = pending.iter().map(|p| p.do_jump_id).collect();
    let mut items = Vec::with_capacity(pending.len());
    for (index, mut p) in pending.into_iter().enumerate() {
        p.item.seq = seq_of(index, "mission")?;
        p.item.current = index == 0;
        if p.item.command == cmd::DO_JUMP {
            let target = p.item.params[0];
            let seq = ids
                .iter()
                .position(|id| id.is_some_and(|id| id as f64 == f64::from(target)))
                .ok_or(PlanError::DoJumpTarget {
                    path: p.path.clone(),
                    target,
                })?;
            p.item.params[0] = seq as f32;
        }
        items.push(p.item);
    }
    Ok(items)
}

fn fence_items(root: &Value) -> Result<Vec<RawItem>, PlanError> {
    let Some(fence) = root.get("geoFence") else {
        return Ok(Vec::new());
    };
    check_version(fence, "geoFence", "geoFence", 2)?;
    let mut out = Vec::new();
    let mut push = |command: u16, p1: f32, lat: f64, lon: f64| -> Result<(), PlanError> {
        out.push(RawItem {
            seq: seq_of(out.len(), "geoFence")?,
            frame: 0,
            command,
            current: out.is_empty(),
            autocontinue: true,
            params: [p1, 0.0, 0.0, 0.0],
            x: xy_to_wire(0, lat),
            y: xy_to_wire(0, lon),
            z: 0.0,
            mission_type: MissionType::Fence,
        });
        Ok(())
    };
    if let Some(polys) = fence.get("polygons") {
        for (i, poly) in array(polys, "geoFence.polygons")?.iter().enumerate() {
            let path = format!("geoFence.polygons[{i}]");
            let inclusion = match poly.get("inclusion") {
                None => true,
                Some(b) => boolean(b, &join(&path, "inclusion"))?,
            };
            let vpath = join(&path, "polygon");
            let vertices = array(field(poly, &path, "polygon")?, &vpath)?;
            let command = if inclusion {
                cmd::NAV_FENCE_POLYGON_VERTEX_INCLUSION
            } else {
                cmd::NAV_FENCE_POLYGON_VERTEX_EXCLUSION
            };
            for (j, v) in vertices.iter().enumerate() {
                let c = coords(v, &format!("{vpath}[{j}]"), 2)?;
                push(command, vertices.len() as f32, c[0], c[1])?;
            }
        }
    }
    if let Some(circles) = fence.get("circles") {
        for (i, c) in array(circles, "geoFence.circles")?.iter().enumerate() {
            let path = format!("geoFence.circles[{i}]");
            let inclusion = match c.get("inclusion") {
                None => true,
                Some(b) => boolean(b, &join(&path, "inclusion"))?,
            };
            let cpath = join(&path, "circle");
            let circle = field(c, &path, "circle")?;
            let center = coords(field(circle, &cpath, "center")?, &join(&cpath, "center"), 2)?;
            let radius = number(field(circle, &cpath, "radius")?, &join(&cpath, "radius"))?;
            let command = if inclusion {
                cmd::NAV_FENCE_CIRCLE_INCLUSION
            } else {
                cmd::NAV_FENCE_CIRCLE_EXCLUSION
            };
            push(command, radius as f32, center[0], center[1])?;
        }
    }
    Ok(out)
}

fn rally_items(root: &Value) -> Result<Vec<RawItem>, PlanError> {
    let Some(rally) = root.get("rallyPoints") else {
        return Ok(Vec::new());
    };
    check_version(rally, "rallyPoints", "rallyPoints", 2)?;
    let Some(points) = rally.get("points") else {
        return Ok(Vec::new());
    };
    array(points, "rallyPoints.points")?
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let c = coords(p, &format!("rallyPoints.points[{i}]"), 3)?;
            Ok(RawItem {
                seq: seq_of(i, "rallyPoints")?,
                frame: 3,
                command: cmd::NAV_RALLY_POINT,
                current: i == 0,
                autocontinue: true,
                params: [0.0; 4],
                x: xy_to_wire(3, c[0]),
                y: xy_to_wire(3, c[1]),
                z: c[2] as f32,
                mission_type: MissionType::Rally,
            })
        })
        .collect()
}

// ---------------------------------------------------------------- .plan export

fn simple_item_json(item: &RawItem) -> Value {
    let mut params = item.params;
    if item.command == cmd::DO_JUMP && params[0].is_finite() {
        params[0] += 1.0; // seq -> doJumpId
    }
    let xy = |v: i32| xy_from_wire(item.frame, v).map_or(Value::Null, json_f64);
    json!({
        "type": "SimpleItem",
        "autoContinue": item.autocontinue,
        "command": item.command,
        "doJumpId": u32::from(item.seq) + 1,
        "frame": item.frame,
        "params": [
            json_f32(params[0]), json_f32(params[1]), json_f32(params[2]), json_f32(params[3]),
            xy(item.x), xy(item.y), json_f32(item.z),
        ],
    })
}

impl PlanFile {
    /// The origin that local-frame fence and rally points are converted through on export:
    /// home (which is the room origin, on the floor), or the default origin.
    fn export_origin(&self) -> GeoOrigin {
        match self.planned_home {
            Some((lat_deg, lon_deg, alt_amsl_m)) => GeoOrigin {
                lat_deg,
                lon_deg,
                alt_amsl_m,
            },
            None => GeoOrigin::default(),
        }
    }

    /// Read a QGroundControl `.plan` file.
    pub fn from_qgc_json(text: &str) -> Result<Self, PlanError> {
        let root: Value = serde_json::from_str(text)?;
        if !root.is_object() {
            return Err(invalid(String::from("(top level)"), "a JSON object", &root));
        }
        let file_type = field(&root, "", "fileType")?;
        if file_type.as_str() != Some("Plan") {
            return Err(PlanError::WrongFileType {
                found: self::text(file_type),
            });
        }
        check_version(&root, "", "plan", 1)?;
        let mission = field(&root, "", "mission")?;
        check_version(mission, "mission", "mission", 2)?;
        let planned_home = match mission.get("plannedHomePosition") {
            None | Some(Value::Null) => None,
            Some(h) => {
                let c = coords(h, "mission.plannedHomePosition", 3)?;
                Some((c[0], c[1], c[2]))
            }
        };
        Ok(Self {
            mission: resolve_jumps(mission_items(mission)?)?,
            fence: fence_items(&root)?,
            rally: rally_items(&root)?,
            planned_home,
        })
    }

    /// Write a QGroundControl `.plan` file (pretty-printed JSON). Items become `SimpleItem`s
    /// with `doJumpId = seq + 1`. Local-frame fence and rally points are converted to
    /// latitude/longitude through home as the origin (or the default origin without a home),
    /// since `geoFence` and `rallyPoints` only hold global coordinates. Fails only for fence items
    /// that are not whole polygons and circles.
    pub fn to_qgc_json(&self) -> Result<String, PlanError> {
        let origin = self.export_origin();
        let fence = decode_fence(&self.fence)
            .map_err(|(seq, result)| PlanError::FenceNotRepresentable { seq, result })?;
        let latlon = |p: &FencePoint| -> [f64; 2] {
            match *p {
                FencePoint::Global { lat_deg, lon_deg } => [lat_deg, lon_deg],
                FencePoint::Local { north_m, east_m } => {
                    let (lat, lon, _) = origin.to_global([north_m, east_m, 0.0]);
                    [lat, lon]
                }
            }
        };
        let polygons: Vec<Value> = fence
            .polygons
            .iter()
            .map(|p| {
                json!({
                    "inclusion": p.kind == FenceKind::Inclusion,
                    "polygon": p.vertices.iter().map(latlon).collect::<Vec<_>>(),
                    "version": 1,
                })
            })
            .collect();
        let circles: Vec<Value> = fence
            .circles
            .iter()
            .map(|c| {
                json!({
                    "circle": { "center": latlon(&c.center), "radius": c.radius_m },
                    "inclusion": c.kind == FenceKind::Inclusion,
                    "version": 1,
                })
            })
            .collect();
        let rally: Vec<Value> = self
            .rally
            .iter()
            .map(|r| rally_point_json(r, &origin))
            .collect();
        let mut mission = Map::new();
        mission.insert("version".into(), json!(2));
        mission.insert("firmwareType".into(), json!(FIRMWARE_TYPE_GENERIC));
        mission.insert("vehicleType".into(), json!(VEHICLE_TYPE_AIRSHIP));
        mission.insert("globalPlanAltitudeMode".into(), json!(1));
        mission.insert("cruiseSpeed".into(), json!(0.3));
        mission.insert("hoverSpeed".into(), json!(0.3));
        if let Some((lat, lon, alt)) = self.planned_home {
            mission.insert("plannedHomePosition".into(), json!([lat, lon, alt]));
        }
        mission.insert(
            "items".into(),
            Value::Array(self.mission.iter().map(simple_item_json).collect()),
        );
        let root = json!({
            "fileType": "Plan",
            "version": 1,
            "groundStation": "blimp",
            "mission": Value::Object(mission),
            "geoFence": { "version": 2, "polygons": polygons, "circles": circles },
            "rallyPoints": { "version": 2, "points": rally },
        });
        // Serializing a `Value` cannot fail.
        Ok(serde_json::to_string_pretty(&root).unwrap_or_default())
    }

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

    /// Read a QGC WPL 110 file. See the module docs: line seq 0 is home.
    pub fn from_wpl(text: &str) -> Result<Self, PlanError> {
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
        let Some((line, header)) = lines.next() else {
            return Err(PlanError::WplHeader {
                line: 1,
                found: String::new(),
            });
        };
        if header.split_whitespace().collect::<Vec<_>>() != ["QGC", "WPL", "110"] {
            return Err(PlanError::WplHeader {
                line,
                found: header.to_string(),
            });
        }
        let mut planned_home = None;
        let mut mission = Vec::new();
        let mut jumps: Vec<(usize, usize)> = Vec::new();
        for (expected, (line, l)) in lines.enumerate() {
            let (mut item, raw_x, raw_y) = wpl_line(line, l)?;
            let expected = seq_of(expected, "mission")?;
            if item.seq != expected {
                return Err(PlanError::WplSequence {
                    line,
                    expected,
                    found: item.seq,
                });
            }
            if expected == 0 {
                if is_global_frame(item.frame) {
                    planned_home = Some((raw_x, raw_y, f64::from(item.z)));
                }
                continue;
            }
            item.seq = expected - 1;
            item.current = item.seq == 0;
            if item.command == cmd::DO_JUMP {
                if item.params[0] == 0.0 {
                    return Err(PlanError::WplJumpToHome { line });
                }
                item.params[0] -= 1.0;
                jumps.push((line, mission.len()));
            }
            mission.push(item);
        }
        // Every jump lands on an item of the file (the .plan it exports must read back).
        for (line, i) in jumps {
            let target = mission[i].params[0];
            if !(target >= 0.0 && target.fract() == 0.0 && (target as usize) < mission.len()) {
                return Err(PlanError::WplJumpTarget {
                    line,
                    target: target + 1.0,
                });
            }
        }
        Ok(Self {
            mission,
            fence: Vec::new(),
            rally: Vec::new(),
            planned_home,
        })
    }

    /// Write the mission as QGC WPL 110: a home line (from [`PlanFile::planned_home`], zeros
    /// without one) at seq 0, then the items from seq 1 with `DO_JUMP` targets shifted up.
    /// Fence and rally plans have no place in WPL and are not written.
    pub fn to_wpl(&self) -> String {
        let mut out = String::from("QGC WPL 110\n");
        let (lat, lon, alt) = self.planned_home.unwrap_or((0.0, 0.0, 0.0));
        out.push_str(&format!(
            "0\t1\t0\t16\t0\t0\t0\t0\t{lat:.7}\t{lon:.7}\t{alt}\t1\n"
        ));
        for item in &self.mission {
            let mut params = item.params;
            if item.command == cmd::DO_JUMP && params[0].is_finite() {
                params[0] += 1.0;
            }
            let xy = |v: i32| -> String {
                match xy_from_wire(item.frame, v) {
                    None => "nan".to_string(),
                    Some(f) if is_global_frame(item.frame) => format!("{f:.7}"),
                    Some(f) if item.frame == FRAME_MISSION => format!("{f}"),
                    Some(f) => format!("{f:.4}"),
                }
            };
            out.push_str(&format!(
                "{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\t{}\n",
                u32::from(item.seq) + 1,
                0,
                item.frame,
                item.command,
                wpl_f32(params[0]),
                wpl_f32(params[1]),
                wpl_f32(params[2]),
                wpl_f32(params[3]),
                xy(item.x),
                xy(item.y),
                wpl_f32(item.z),
                u8::from(item.autocontinue),
            ));
        }
        out
    }
}

fn rally_point_json(r: &RawItem, origin: &GeoOrigin) -> Value {
    // Rally points in a .plan are [lat, lon, alt above home]; other frames are converted.
    match Position::decode(r.frame, r.x, r.y, r.z, false) {
        Ok(Position::Global {
            lat_deg,
            lon_deg,
            alt_m,
            alt,
        }) => {
            let alt_rel = match alt {
                crate::AltitudeRef::Amsl => alt_m - origin.alt_amsl_m,
                crate::AltitudeRef::RelativeHome | crate::AltitudeRef::Terrain => alt_m,
            };
            json!([lat_deg, lon_deg, alt_rel])
        }
        Ok(Position::Local { ned_m }) => {
            let (lat, lon, _) = origin.to_global(ned_m);
            json!([lat, lon, -ned_m[2]])
        }
        // Not a valid rally point: keep what there is, degrees if global.
        _ => json!([
            xy_from_wire(r.frame, r.x).map_or(Value::Null, json_f64),
            xy_from_wire(r.frame, r.y).map_or(Value::Null, json_f64),
            json_f32(r.z)
        ]),
    }
}

/// An `f32` as WPL writes it: shortest round-trip form, `nan` for NaN (as Python prints it).
fn wpl_f32(v: f32) -> String {
    if v.is_nan() {
        "nan".to_string()
    } else {
        format!("{v}")
    }
}

/// One WPL item line: the item (x/y in wire form) and x/y as written (for the home position).
fn wpl_line(line: usize, l: &str) -> Result<(RawItem, f64, f64), PlanError> {
    const NAMES: [&str; 12] = [
        "seq",
        "current",
        "frame",
        "command",
        "param1",
        "param2",
        "param3",
        "param4",
        "x/lat",
        "y/lon",
        "z/alt",
        "autocontinue",
    ];
    let fields: Vec<&str> = l.split_whitespace().collect();
    if fields.len() != 12 {
        return Err(PlanError::WplFieldCount {
            line,
            found: fields.len(),
        });
    }
    let bad = |i: usize, expected: &'static str| PlanError::WplField {
        line,
        field: i + 1,
        name: NAMES[i],
        value: fields[i].to_string(),
        expected,
    };
    let int = |i: usize, max: u32, expected: &'static str| -> Result<u32, PlanError> {
        fields[i]
            .parse::<u32>()
            .ok()
            .filter(|v| *v <= max)
            .ok_or_else(|| bad(i, expected))
    };
    let float = |i: usize| -> Result<f64, PlanError> {
        fields[i].parse::<f64>().map_err(|_| bad(i, "a number"))
    };
    let seq = int(0, u32::from(u16::MAX), "an integer 0..65535")? as u16;
    let current = int(1, 1, "0 or 1")? == 1;
    let frame = int(2, 255, "a MAV_FRAME number 0..255")? as u8;
    let command = int(3, u32::from(u16::MAX), "a MAV_CMD number 0..65535")? as u16;
    let mut params = [0f32; 4];
    for (k, p) in params.iter_mut().enumerate() {
        *p = float(4 + k)? as f32;
    }
    // Coordinates must be finite: `33.7e771000` parses as infinity, which a `.plan` cannot hold
    // (JSON null) (found by fuzz/plan_files).
    let finite = |i: usize| -> Result<f64, PlanError> {
        let v = float(i)?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(bad(i, "a finite number"))
        }
    };
    let x = finite(8)?;
    let y = finite(9)?;
    // z is an f32 on the wire: 1e300 is finite as f64 but not as f32.
    let z = finite(10)? as f32;
    if !z.is_finite() {
        return Err(bad(10, "a number within f32 range"));
    }
    let autocontinue = int(11, 1, "0 or 1")? == 1;
    // pymavlink reads a command-0 home line as NAV_WAYPOINT.
    let command = if seq == 0 && command == 0 {
        cmd::NAV_WAYPOINT
    } else {
        command
    };
    Ok((
        RawItem {
            seq,
            frame,
            command,
            current,
            autocontinue,
            params,
            x: xy_to_wire(frame, x),
            y: xy_to_wire(frame, y),
            z,
            mission_type: MissionType::Mission,
        },
        x,
        y,
    ))
}
