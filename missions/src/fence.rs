//! Geofence and rally-point plans: decoding and the containment test.

use mavlink::dialects::common::MavMissionResult;
use serde::{Deserialize, Serialize};

use crate::command::{Position, cmd};
use crate::geo::GeoOrigin;
use crate::raw::{MissionType, RawItem};

use MavMissionResult::{
    MAV_MISSION_INVALID, MAV_MISSION_INVALID_PARAM1, MAV_MISSION_INVALID_PARAM5_X,
    MAV_MISSION_INVALID_SEQUENCE, MAV_MISSION_UNSUPPORTED, MAV_MISSION_UNSUPPORTED_FRAME,
};

/// Whether the vehicle must stay inside or outside a fence zone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FenceKind {
    /// The vehicle must stay inside.
    Inclusion,
    /// The vehicle must stay outside.
    Exclusion,
}

/// A horizontal point of a fence (fences are 2-D; item altitudes are ignored).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FencePoint {
    /// Room frame, metres.
    Local {
        /// North, metres.
        north_m: f64,
        /// East, metres.
        east_m: f64,
    },
    /// Geodetic, converted through the [`GeoOrigin`].
    Global {
        /// Latitude, degrees.
        lat_deg: f64,
        /// Longitude, degrees.
        lon_deg: f64,
    },
}

impl FencePoint {
    /// `[north, east]` metres in the room frame.
    pub fn resolve(&self, origin: &GeoOrigin) -> [f64; 2] {
        match *self {
            Self::Local { north_m, east_m } => [north_m, east_m],
            Self::Global { lat_deg, lon_deg } => {
                let [n, e, _] = origin.to_ned(lat_deg, lon_deg, origin.alt_amsl_m);
                [n, e]
            }
        }
    }

    fn decode(raw: &RawItem) -> Result<Self, MavMissionResult> {
        // Altitude is irrelevant for a fence vertex: decode with a dummy z.
        match Position::decode(raw.frame, raw.x, raw.y, 0.0, false)? {
            Position::Local { ned_m } => Ok(Self::Local {
                north_m: ned_m[0],
                east_m: ned_m[1],
            }),
            Position::Global {
                lat_deg, lon_deg, ..
            } => Ok(Self::Global { lat_deg, lon_deg }),
            Position::Offset { .. } | Position::Current { .. } => {
                Err(MAV_MISSION_UNSUPPORTED_FRAME)
            }
        }
    }
}

/// A polygon zone (`MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION/EXCLUSION`, param1 = vertex count).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FencePolygon {
    /// Inside or outside.
    pub kind: FenceKind,
    /// At least three vertices, in order; the polygon must not self-intersect.
    pub vertices: Vec<FencePoint>,
}

/// A circle zone (`MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION/EXCLUSION`, param1 = radius).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct FenceCircle {
    /// Inside or outside.
    pub kind: FenceKind,
    /// Centre of the circle.
    pub center: FencePoint,
    /// Radius, metres, > 0.
    pub radius_m: f64,
}

/// The geofence of a `MissionType::Fence` plan.
///
/// Semantics of [`Geofence::contains`] (MAVLink's, per zone: "the vehicle must stay within /
/// outside this area"): a point is allowed when it is inside **every** inclusion zone and
/// outside **every** exclusion zone. An empty fence allows everything. The test is horizontal
/// only. Points exactly on an edge may fall either way.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Geofence {
    /// Polygon zones.
    pub polygons: Vec<FencePolygon>,
    /// Circle zones.
    pub circles: Vec<FenceCircle>,
}

fn point_in_polygon(p: [f64; 2], vertices: &[[f64; 2]]) -> bool {
    // Even-odd ray casting along +east.
    let n = vertices.len();
    if n < 3 {
        return false;
    }
    let mut inside = false;
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (vertices[i], vertices[j]);
        if (a[0] > p[0]) != (b[0] > p[0]) {
            let east_at = a[1] + (p[0] - a[0]) * (b[1] - a[1]) / (b[0] - a[0]);
            if p[1] < east_at {
                inside = !inside;
            }
        }
        j = i;
    }
    inside
}

impl Geofence {
    /// `true` when there are no zones.
    pub fn is_empty(&self) -> bool {
        self.polygons.is_empty() && self.circles.is_empty()
    }

    /// Whether a room-frame position (NED metres; `down` ignored) is allowed by the fence.
    pub fn contains(&self, origin: &GeoOrigin, ned_m: [f64; 3]) -> bool {
        let p = [ned_m[0], ned_m[1]];
        let polygons_ok = self.polygons.iter().all(|poly| {
            let vs: Vec<[f64; 2]> = poly.vertices.iter().map(|v| v.resolve(origin)).collect();
            let inside = point_in_polygon(p, &vs);
            match poly.kind {
                FenceKind::Inclusion => inside,
                FenceKind::Exclusion => !inside,
            }
        });
        let circles_ok = self.circles.iter().all(|c| {
            let [n, e] = c.center.resolve(origin);
            let inside = (p[0] - n).hypot(p[1] - e) <= c.radius_m;
            match c.kind {
                FenceKind::Inclusion => inside,
                FenceKind::Exclusion => !inside,
            }
        });
        polygons_ok && circles_ok
    }

    /// The wire items of this fence, numbered from 0.
    pub fn to_raw(&self) -> Vec<RawItem> {
        let mut out = Vec::new();
        let mut push = |command: u16, p1: f32, point: &FencePoint| {
            let (frame, x, y) = match *point {
                FencePoint::Local { north_m, east_m } => (
                    1,
                    (north_m * 1e4).round() as i32,
                    (east_m * 1e4).round() as i32,
                ),
                FencePoint::Global { lat_deg, lon_deg } => (
                    0,
                    (lat_deg * 1e7).round() as i32,
                    (lon_deg * 1e7).round() as i32,
                ),
            };
            let seq = out.len() as u16;
            out.push(RawItem {
                seq,
                frame,
                command,
                current: false,
                autocontinue: true,
                params: [p1, 0.0, 0.0, 0.0],
                x,
                y,
                z: 0.0,
                mission_type: MissionType::Fence,
            });
        };
        for poly in &self.polygons {
            let command = match poly.kind {
                FenceKind::Inclusion => cmd::NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                FenceKind::Exclusion => cmd::NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
            };
            for v in &poly.vertices {
                push(command, poly.vertices.len() as f32, v);
            }
        }
        for c in &self.circles {
            let command = match c.kind {
                FenceKind::Inclusion => cmd::NAV_FENCE_CIRCLE_INCLUSION,
                FenceKind::Exclusion => cmd::NAV_FENCE_CIRCLE_EXCLUSION,
            };
            push(command, c.radius_m as f32, &c.center);
        }
        out
    }
}

/// Check one fence item on its own (command, frame, parameters).
pub(crate) fn check_fence_item(raw: &RawItem) -> Result<(), MavMissionResult> {
    if raw.mission_type != MissionType::Fence {
        return Err(MAV_MISSION_INVALID);
    }
    match raw.command {
        cmd::NAV_FENCE_POLYGON_VERTEX_INCLUSION | cmd::NAV_FENCE_POLYGON_VERTEX_EXCLUSION => {
            let n = raw.params[0];
            if !(n.is_finite() && n >= 3.0 && n.fract() == 0.0 && n <= f32::from(u16::MAX)) {
                return Err(MAV_MISSION_INVALID_PARAM1);
            }
        }
        cmd::NAV_FENCE_CIRCLE_INCLUSION | cmd::NAV_FENCE_CIRCLE_EXCLUSION => {
            let r = raw.params[0];
            if !(r.is_finite() && r > 0.0) {
                return Err(MAV_MISSION_INVALID_PARAM1);
            }
        }
        _ => return Err(MAV_MISSION_UNSUPPORTED),
    }
    FencePoint::decode(raw).map(|_| ())
}

/// Decode a fence plan. Polygon vertices must come in runs of exactly param1 consecutive items
/// of the same command; a run that is cut short is `INVALID_PARAM1` at the first item that does
/// not fit. Seqs must equal their index (`INVALID_SEQUENCE`).
pub fn decode_fence(items: &[RawItem]) -> Result<Geofence, (u16, MavMissionResult)> {
    let mut fence = Geofence::default();
    let mut open: Option<(u16, f32, FencePolygon)> = None; // (command, count, polygon so far)
    for (index, raw) in items.iter().enumerate() {
        if usize::from(raw.seq) != index {
            return Err((raw.seq, MAV_MISSION_INVALID_SEQUENCE));
        }
        check_fence_item(raw).map_err(|r| (raw.seq, r))?;
        let point = FencePoint::decode(raw).map_err(|r| (raw.seq, r))?;
        let kind = match raw.command {
            cmd::NAV_FENCE_POLYGON_VERTEX_INCLUSION | cmd::NAV_FENCE_CIRCLE_INCLUSION => {
                FenceKind::Inclusion
            }
            _ => FenceKind::Exclusion,
        };
        let is_vertex = matches!(
            raw.command,
            cmd::NAV_FENCE_POLYGON_VERTEX_INCLUSION | cmd::NAV_FENCE_POLYGON_VERTEX_EXCLUSION
        );
        if let Some((command, count, _)) = &open
            && (!is_vertex || raw.command != *command || raw.params[0] != *count)
        {
            return Err((raw.seq, MAV_MISSION_INVALID_PARAM1));
        }
        if is_vertex {
            let (command, count, mut poly) = open.take().unwrap_or((
                raw.command,
                raw.params[0],
                FencePolygon {
                    kind,
                    vertices: Vec::new(),
                },
            ));
            poly.vertices.push(point);
            if poly.vertices.len() as f32 == count {
                fence.polygons.push(poly);
            } else {
                open = Some((command, count, poly));
            }
        } else {
            fence.circles.push(FenceCircle {
                kind,
                center: point,
                radius_m: f64::from(raw.params[0]),
            });
        }
    }
    if let Some((_, _, poly)) = open {
        // The last polygon ran out of items.
        let seq = items.len().saturating_sub(poly.vertices.len()) as u16;
        return Err((seq, MAV_MISSION_INVALID_PARAM1));
    }
    Ok(fence)
}

/// Check one rally item on its own.
pub(crate) fn check_rally_item(raw: &RawItem) -> Result<Position, MavMissionResult> {
    if raw.mission_type != MissionType::Rally {
        return Err(MAV_MISSION_INVALID);
    }
    if raw.command != cmd::NAV_RALLY_POINT {
        return Err(MAV_MISSION_UNSUPPORTED);
    }
    match Position::decode(raw.frame, raw.x, raw.y, raw.z, false)? {
        Position::Offset { .. } => Err(MAV_MISSION_UNSUPPORTED_FRAME),
        Position::Current { .. } => Err(MAV_MISSION_INVALID_PARAM5_X),
        p @ (Position::Local { .. } | Position::Global { .. }) => Ok(p),
    }
}

/// Decode a rally plan (`MAV_CMD_NAV_RALLY_POINT` items) into RTL targets.
pub fn decode_rally(items: &[RawItem]) -> Result<Vec<Position>, (u16, MavMissionResult)> {
    items
        .iter()
        .enumerate()
        .map(|(index, raw)| {
            if usize::from(raw.seq) != index {
                return Err((raw.seq, MAV_MISSION_INVALID_SEQUENCE));
            }
            check_rally_item(raw).map_err(|r| (raw.seq, r))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vertex(seq: u16, command: u16, n: f32, north_m: f64, east_m: f64) -> RawItem {
        RawItem {
            seq,
            frame: 1,
            command,
            current: false,
            autocontinue: true,
            params: [n, 0.0, 0.0, 0.0],
            x: (north_m * 1e4) as i32,
            y: (east_m * 1e4) as i32,
            z: 0.0,
            mission_type: MissionType::Fence,
        }
    }

    const INC: u16 = cmd::NAV_FENCE_POLYGON_VERTEX_INCLUSION;
    const EXC: u16 = cmd::NAV_FENCE_POLYGON_VERTEX_EXCLUSION;

    fn room_fence() -> Vec<RawItem> {
        vec![
            // 3 m x 3 m inclusion square around the origin.
            vertex(0, INC, 4.0, -1.5, -1.5),
            vertex(1, INC, 4.0, -1.5, 1.5),
            vertex(2, INC, 4.0, 1.5, 1.5),
            vertex(3, INC, 4.0, 1.5, -1.5),
            // A pillar: exclusion triangle.
            vertex(4, EXC, 3.0, 0.5, 0.5),
            vertex(5, EXC, 3.0, 0.5, 1.0),
            vertex(6, EXC, 3.0, 1.0, 0.75),
            // Exclusion circle of 0.3 m at (-1, -1).
            vertex(7, cmd::NAV_FENCE_CIRCLE_EXCLUSION, 0.3, -1.0, -1.0),
        ]
    }

    #[test]
    fn fence_contains_inclusion_and_exclusions() {
        let fence = decode_fence(&room_fence()).expect("valid fence");
        assert_eq!(fence.polygons.len(), 2);
        assert_eq!(fence.circles.len(), 1);
        let o = GeoOrigin::default();
        assert!(fence.contains(&o, [0.0, 0.0, -1.8]));
        assert!(!fence.contains(&o, [2.0, 0.0, -1.8]), "outside the room");
        assert!(!fence.contains(&o, [0.7, 0.75, -1.0]), "inside the pillar");
        assert!(!fence.contains(&o, [-1.1, -1.0, -1.0]), "inside the circle");
        assert!(fence.contains(&o, [-1.4, -0.5, -1.0]));
    }

    #[test]
    fn empty_fence_allows_everything() {
        let fence = decode_fence(&[]).expect("empty");
        assert!(fence.is_empty());
        assert!(fence.contains(&GeoOrigin::default(), [100.0, -50.0, 0.0]));
    }

    #[test]
    fn fence_to_raw_round_trips() {
        let fence = decode_fence(&room_fence()).expect("valid fence");
        let again = decode_fence(&fence.to_raw()).expect("valid fence");
        assert_eq!(fence, again);
    }

    #[test]
    fn global_fence_matches_local() {
        let o = GeoOrigin::default();
        let corners = [[-1.5, -1.5], [-1.5, 1.5], [1.5, 1.5], [1.5, -1.5]];
        let items: Vec<RawItem> = corners
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let (lat, lon, _) = o.to_global([c[0], c[1], 0.0]);
                RawItem {
                    frame: 0,
                    x: (lat * 1e7).round() as i32,
                    y: (lon * 1e7).round() as i32,
                    ..vertex(i as u16, INC, 4.0, 0.0, 0.0)
                }
            })
            .collect();
        let fence = decode_fence(&items).expect("valid");
        assert!(fence.contains(&o, [1.4, 1.4, 0.0]));
        assert!(!fence.contains(&o, [1.6, 0.0, 0.0]));
    }

    #[test]
    fn broken_polygon_runs_are_rejected() {
        let mut items = room_fence();
        items.truncate(3); // a 4-vertex polygon with only 3 vertices
        assert_eq!(decode_fence(&items), Err((0, MAV_MISSION_INVALID_PARAM1)));
        let mut items = room_fence();
        items[2].params[0] = 5.0;
        assert_eq!(decode_fence(&items), Err((2, MAV_MISSION_INVALID_PARAM1)));
        let mut items = room_fence();
        items[1].params[0] = 2.0;
        assert_eq!(decode_fence(&items), Err((1, MAV_MISSION_INVALID_PARAM1)));
    }

    #[test]
    fn bad_fence_items() {
        let mut circle = vertex(0, cmd::NAV_FENCE_CIRCLE_INCLUSION, -1.0, 0.0, 0.0);
        assert_eq!(check_fence_item(&circle), Err(MAV_MISSION_INVALID_PARAM1));
        circle.params[0] = 2.0;
        circle.frame = 7;
        assert_eq!(
            check_fence_item(&circle),
            Err(MAV_MISSION_UNSUPPORTED_FRAME)
        );
        circle.frame = 1;
        circle.command = cmd::NAV_WAYPOINT;
        assert_eq!(check_fence_item(&circle), Err(MAV_MISSION_UNSUPPORTED));
    }

    #[test]
    fn rally_points_decode() {
        let o = GeoOrigin::default();
        let (lat, lon, _) = o.to_global([1.0, 1.0, 0.0]);
        let items = vec![RawItem {
            seq: 0,
            frame: 3,
            command: cmd::NAV_RALLY_POINT,
            current: false,
            autocontinue: true,
            params: [0.0; 4],
            x: (lat * 1e7).round() as i32,
            y: (lon * 1e7).round() as i32,
            z: 1.5,
            mission_type: MissionType::Rally,
        }];
        let points = decode_rally(&items).expect("valid");
        let ned = points[0].resolve(&o, [0.0; 3]);
        assert!((ned[0] - 1.0).abs() < 0.02 && (ned[1] - 1.0).abs() < 0.02);
        assert_eq!(ned[2], -1.5);
        let mut bad = items.clone();
        bad[0].x = 0;
        bad[0].y = 0;
        assert_eq!(decode_rally(&bad), Err((0, MAV_MISSION_INVALID_PARAM5_X)));
    }
}
