//! QGC WPL 110, the text format of MAVProxy and Mission Planner: read ([`PlanFile::from_wpl`])
//! and written ([`PlanFile::to_wpl`]).

use super::{PlanError, PlanFile, seq_of};
use crate::command::cmd;
use crate::raw::{FRAME_MISSION, MissionType, RawItem, is_global_frame, xy_from_wire, xy_to_wire};

impl PlanFile {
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

/// An `f32` as WPL writes it: shortest round-trip form, `nan` for NaN (as Python prints it).
pub(super) fn wpl_f32(v: f32) -> String {
    if v.is_nan() {
        "nan".to_string()
    } else {
        format!("{v}")
    }
}

/// One WPL item line: the item (x/y in wire form) and x/y as written (for the home position).
pub(super) fn wpl_line(line: usize, l: &str) -> Result<(RawItem, f64, f64), PlanError> {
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
