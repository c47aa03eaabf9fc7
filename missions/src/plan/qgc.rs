//! QGroundControl's `.plan` JSON: read ([`PlanFile::from_qgc_json`]) and written
//! ([`PlanFile::to_qgc_json`]), with the JSON helpers both sides use.

use serde_json::{Map, Value, json};

use super::{PlanError, PlanFile, seq_of};
use crate::Position;
use crate::command::cmd;
use crate::fence::{FenceKind, FencePoint, decode_fence};
use crate::geo::GeoOrigin;
use crate::raw::{MissionType, RawItem, xy_from_wire, xy_to_wire};

/// The `MAV_AUTOPILOT_GENERIC` and `MAV_TYPE_AIRSHIP` numbers written into exported plans.
const FIRMWARE_TYPE_GENERIC: u64 = 0;
const VEHICLE_TYPE_AIRSHIP: u64 = 7;

// JSON helpers

pub(super) fn text(v: &Value) -> String {
    v.to_string()
}

pub(super) fn field<'a>(obj: &'a Value, path: &str, key: &str) -> Result<&'a Value, PlanError> {
    obj.get(key).ok_or_else(|| PlanError::MissingField {
        path: join(path, key),
    })
}

pub(super) fn join(path: &str, key: &str) -> String {
    if path.is_empty() {
        key.to_string()
    } else {
        format!("{path}.{key}")
    }
}

pub(super) fn invalid(path: String, expected: &'static str, found: &Value) -> PlanError {
    PlanError::InvalidField {
        path,
        expected,
        found: text(found),
    }
}

pub(super) fn array<'a>(v: &'a Value, path: &str) -> Result<&'a Vec<Value>, PlanError> {
    v.as_array()
        .ok_or_else(|| invalid(path.to_string(), "an array", v))
}

pub(super) fn number(v: &Value, path: &str) -> Result<f64, PlanError> {
    v.as_f64()
        .ok_or_else(|| invalid(path.to_string(), "a number", v))
}

/// A number or `null` (read as NaN).
pub(super) fn number_or_null(v: &Value, path: &str) -> Result<f64, PlanError> {
    if v.is_null() {
        Ok(f64::NAN)
    } else {
        number(v, path)
    }
}

pub(super) fn integer<T: TryFrom<u64>>(
    v: &Value,
    path: &str,
    expected: &'static str,
) -> Result<T, PlanError> {
    v.as_u64()
        .and_then(|n| T::try_from(n).ok())
        .ok_or_else(|| invalid(path.to_string(), expected, v))
}

pub(super) fn boolean(v: &Value, path: &str) -> Result<bool, PlanError> {
    v.as_bool()
        .ok_or_else(|| invalid(path.to_string(), "true or false", v))
}

pub(super) fn check_version(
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
pub(super) fn coords(v: &Value, path: &str, n: usize) -> Result<Vec<f64>, PlanError> {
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

pub(super) fn json_f32(v: f32) -> Value {
    if v.is_nan() {
        Value::Null
    } else {
        json!(f64::from(v))
    }
}

pub(super) fn json_f64(v: f64) -> Value {
    if v.is_finite() { json!(v) } else { Value::Null }
}

// Import

/// A mission item read from a `.plan`, before DO_JUMP targets are resolved.
pub(super) struct Pending {
    item: RawItem,
    do_jump_id: Option<u64>,
    path: String,
}

pub(super) fn simple_item(v: &Value, path: &str) -> Result<Pending, PlanError> {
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

pub(super) fn mission_items(mission: &Value) -> Result<Vec<Pending>, PlanError> {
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

pub(super) fn resolve_jumps(pending: Vec<Pending>) -> Result<Vec<RawItem>, PlanError> {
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

pub(super) fn fence_items(root: &Value) -> Result<Vec<RawItem>, PlanError> {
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

pub(super) fn rally_items(root: &Value) -> Result<Vec<RawItem>, PlanError> {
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

// Export

pub(super) fn simple_item_json(item: &RawItem) -> Value {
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
    pub(super) fn export_origin(&self) -> GeoOrigin {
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
}

pub(super) fn rally_point_json(r: &RawItem, origin: &GeoOrigin) -> Value {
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
