//! QGroundControl `.plan` and QGC WPL 110 files: fixtures (made by `data/make_fixtures.py`),
//! malformed files with errors that name the problem, and round trips.

use std::path::PathBuf;

use missions::plan::{PlanError, PlanFile};
use missions::{
    Command, GeoOrigin, MavMissionResult, MissionType, Position, RawItem, decode_fence,
    decode_mission, decode_rally,
};
use proptest::prelude::*;

fn fixture(name: &str) -> String {
    let path: PathBuf = [env!("CARGO_MANIFEST_DIR"), "tests", "data", name]
        .iter()
        .collect();
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn assert_square_mission(mission: &[RawItem]) {
    let items = decode_mission(mission).expect("a valid mission");
    assert_eq!(items.len(), 7);
    assert!(matches!(items[0].command, Command::Takeoff { .. }));
    assert!(mission[0].current && !mission[1].current);
    let o = GeoOrigin::default();
    let corners: Vec<[f64; 3]> = items[1..5]
        .iter()
        .map(|it| match it.command {
            Command::Waypoint {
                position,
                acceptance_radius_m,
                ..
            } => {
                assert_eq!(acceptance_radius_m, Some(0.25));
                position.resolve(&o, [0.0; 3])
            }
            c => panic!("{c:?}"),
        })
        .collect();
    for (got, want) in corners
        .iter()
        .zip([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    {
        assert!(
            (got[0] - want[0]).abs() < 0.02 && (got[1] - want[1]).abs() < 0.02,
            "{got:?}"
        );
        assert!((got[2] + 1.8).abs() < 1e-5, "{got:?}");
    }
    assert_eq!(
        items[5].command,
        Command::DoJump {
            target_seq: 1,
            repeat: 1
        },
        "doJumpId 2 is the first corner, seq 1"
    );
    assert_eq!(items[6].command, Command::ReturnToLaunch);
}

#[test]
fn qgc_square_plan() {
    let plan = PlanFile::from_qgc_json(&fixture("square.plan")).expect("parses");
    assert_square_mission(&plan.mission);
    assert_eq!(plan.planned_home, Some((33.7771, -84.398, 290.0)));
    let fence = decode_fence(&plan.fence).expect("valid fence");
    assert_eq!((fence.polygons.len(), fence.circles.len()), (1, 1));
    let o = GeoOrigin::default();
    assert!(fence.contains(&o, [0.0, 0.0, -1.8]));
    assert!(!fence.contains(&o, [0.0, 1.3, -1.8]), "the pillar");
    assert!(!fence.contains(&o, [2.0, 0.0, -1.8]), "outside the room");
    let rally = decode_rally(&plan.rally).expect("valid rally");
    let ned = rally[0].resolve(&o, [0.0; 3]);
    assert!((ned[0] + 1.2).abs() < 0.02 && ned[1].abs() < 0.02 && ned[2] == -1.0);
    assert_eq!(plan.validate(), Ok(()));
}

#[test]
fn qgc_survey_complex_item_expands() {
    let plan = PlanFile::from_qgc_json(&fixture("survey.plan")).expect("parses");
    // Takeoff, 5 generated items, RTL.
    assert_eq!(plan.mission.len(), 7);
    assert_eq!(
        plan.mission[2].command, 206,
        "the camera trigger QGC put in the survey"
    );
    assert_eq!(
        plan.validate(),
        Err((
            MissionType::Mission,
            2,
            MavMissionResult::MAV_MISSION_UNSUPPORTED
        )),
        "the file reads, but the blimp refuses the camera command"
    );
}

#[test]
fn malformed_plans_name_the_problem() {
    let cases: &[(&str, &str)] = &[
        ("wrong_file_type.plan", "fileType is \"GeoFence\""),
        (
            "wrong_overall_version.plan",
            "plan version 2 is not supported (expected 1)",
        ),
        (
            "wrong_mission_version.plan",
            "mission version 1 is not supported (expected 2)",
        ),
        (
            "wrong_fence_version.plan",
            "geoFence version 1 is not supported (expected 2)",
        ),
        ("without_mission.plan", "missing field mission"),
        (
            "missing_params.plan",
            "missing field mission.items[2].params",
        ),
        (
            "params_wrong_length.plan",
            "field mission.items[1].params must be an array of 7",
        ),
        (
            "bad_do_jump.plan",
            "mission.items[5]: DO_JUMP to doJumpId 42",
        ),
        (
            "survey_missing_items.plan",
            "missing field mission.items[1].TransectStyleComplexItem.Items",
        ),
        (
            "structure_scan.plan",
            "mission.items[1].complexItemType: item type \"StructureScan\"",
        ),
        ("not_json.plan", "not a JSON document"),
    ];
    for (name, want) in cases {
        let err = PlanFile::from_qgc_json(&fixture(name)).expect_err(name);
        let msg = err.to_string();
        assert!(
            msg.contains(want),
            "{name}: {msg:?} does not contain {want:?}"
        );
    }
}

#[test]
fn plan_round_trip() {
    let plan = PlanFile::from_qgc_json(&fixture("square.plan")).expect("parses");
    let json = plan.to_qgc_json().expect("writes");
    let again = PlanFile::from_qgc_json(&json).expect("reads back");
    assert_eq!(again, plan);
    // And QGroundControl's required keys are there.
    let v: serde_json::Value = serde_json::from_str(&json).expect("json");
    assert_eq!(
        v["mission"]["items"][5]["params"][0], 2.0,
        "DO_JUMP back to doJumpId 2"
    );
    assert_eq!(
        v["mission"]["items"][1]["params"][3],
        serde_json::Value::Null,
        "NaN yaw is null"
    );
    assert_eq!(v["mission"]["vehicleType"], 7);
}

#[test]
fn plan_export_converts_local_fence_and_rally() {
    let mut plan = PlanFile::from_qgc_json(&fixture("square.plan")).expect("parses");
    plan.fence = missions::Geofence {
        polygons: vec![],
        circles: vec![missions::FenceCircle {
            kind: missions::FenceKind::Inclusion,
            center: missions::FencePoint::Local {
                north_m: 1.0,
                east_m: 0.0,
            },
            radius_m: 2.0,
        }],
    }
    .to_raw();
    let json = plan.to_qgc_json().expect("writes");
    let again = PlanFile::from_qgc_json(&json).expect("reads back");
    let fence = decode_fence(&again.fence).expect("valid");
    let o = GeoOrigin::default();
    assert!(fence.contains(&o, [2.9, 0.0, 0.0]) && !fence.contains(&o, [3.1, 0.0, 0.0]));
    // A fence cut short cannot be written.
    plan.fence = decode_fence(
        &PlanFile::from_qgc_json(&fixture("square.plan"))
            .expect("ok")
            .fence,
    )
    .expect("valid")
    .to_raw();
    plan.fence.truncate(2);
    assert!(matches!(
        plan.to_qgc_json(),
        Err(PlanError::FenceNotRepresentable { .. })
    ));
}

#[test]
fn wpl_square() {
    let plan = PlanFile::from_wpl(&fixture("square.waypoints")).expect("parses");
    assert_eq!(plan.planned_home, Some((33.7771, -84.398, 290.0)));
    assert_eq!(plan.mission.len(), 8);
    let items = decode_mission(&plan.mission).expect("valid");
    assert!(matches!(
        items[0].command,
        Command::Takeoff {
            position: Position::Current { .. }
        }
    ));
    // The first five items are the same square as the .plan fixture.
    let from_plan = PlanFile::from_qgc_json(&fixture("square.plan")).expect("parses");
    for (a, b) in plan.mission[1..5].iter().zip(&from_plan.mission[1..5]) {
        assert_eq!(
            (a.x, a.y, a.z, a.frame, a.command),
            (b.x, b.y, b.z, b.frame, b.command)
        );
    }
    assert_eq!(
        items[5].command,
        Command::Waypoint {
            position: Position::Local {
                ned_m: [0.5, -0.25, f64::from(-1.2f32)]
            },
            hold_s: 1.5,
            acceptance_radius_m: None,
            yaw_rad: Some(0.0),
        }
    );
    assert_eq!(
        items[6].command,
        Command::DoJump {
            target_seq: 1,
            repeat: 1
        },
        "WPL seq 2 is mission seq 1"
    );
}

#[test]
fn wpl_errors_give_the_line() {
    let cases: &[(&str, &str)] = &[
        (
            "wpl_bad_header.waypoints",
            "line 1: expected the header \"QGC WPL 110\", found \"QGC WPL 100\"",
        ),
        (
            "wpl_field_count.waypoints",
            "line 5: expected 12 fields, found 11",
        ),
        (
            "wpl_bad_number.waypoints",
            "line 5, field 8 (param4): \"abc\" is not a number",
        ),
        (
            "wpl_bad_sequence.waypoints",
            "line 11: sequence number 9, expected 6",
        ),
        (
            "wpl_jump_home.waypoints",
            "line 12: DO_JUMP to seq 0, the home position",
        ),
    ];
    for (name, want) in cases {
        let err = PlanFile::from_wpl(&fixture(name)).expect_err(name);
        let msg = err.to_string();
        assert!(
            msg.contains(want),
            "{name}: {msg:?} does not contain {want:?}"
        );
    }
    assert!(matches!(
        PlanFile::from_wpl(""),
        Err(PlanError::WplHeader { line: 1, .. })
    ));
}

#[test]
fn wpl_round_trip_and_format() {
    let plan = PlanFile::from_wpl(&fixture("square.waypoints")).expect("parses");
    let text = plan.to_wpl();
    assert!(text.starts_with("QGC WPL 110\n0\t1\t0\t16\t"));
    for line in text.lines().skip(1) {
        assert_eq!(line.split('\t').count(), 12, "{line:?}");
    }
    let again = PlanFile::from_wpl(&text).expect("reads back");
    assert_eq!(again, plan);
}

#[test]
fn parse_detects_the_format() {
    assert!(PlanFile::parse(&fixture("square.waypoints")).is_ok());
    assert!(PlanFile::parse(&fixture("square.plan")).is_ok());
    assert!(matches!(
        PlanFile::parse(&fixture("wrong_file_type.plan")),
        Err(PlanError::WrongFileType { .. })
    ));
}

/// Mission items that both formats can carry: global (degE7), local (x 1e4) and
/// MAV_FRAME_MISSION items with arbitrary finite or NaN params.
fn any_item() -> impl Strategy<Value = RawItem> {
    let param = prop_oneof![
        3 => -1000.0f32..1000.0,
        1 => Just(f32::NAN),
        1 => Just(0.0f32),
    ];
    (
        prop_oneof![
            Just(0u8),
            Just(3),
            Just(10),
            Just(1),
            Just(4),
            Just(7),
            Just(2)
        ],
        prop_oneof![
            Just(16u16),
            Just(19),
            Just(21),
            Just(22),
            Just(115),
            Just(178),
            Just(31_000)
        ],
        prop::array::uniform4(param),
        -900_000_000i32..900_000_000,
        -1_800_000_000i32..1_800_000_000,
        -100.0f32..1000.0,
        any::<bool>(),
    )
        .prop_map(|(frame, command, params, x, y, z, autocontinue)| {
            let (x, y) = match frame {
                0 | 3 | 10 => (x, y),
                2 => (x % 10_000, y % 10_000),
                _ => (x % 1_000_000, y % 1_000_000),
            };
            RawItem {
                seq: 0,
                frame,
                command,
                current: false,
                autocontinue,
                params,
                x,
                y,
                z,
                mission_type: MissionType::Mission,
            }
        })
}

proptest! {
    #[test]
    fn both_formats_round_trip_any_mission(mut items in prop::collection::vec(any_item(), 0..20)) {
        for (i, it) in items.iter_mut().enumerate() {
            it.seq = i as u16;
            it.current = i == 0;
        }
        let plan = PlanFile {
            mission: items,
            fence: vec![],
            rally: vec![],
            planned_home: Some((33.7771, -84.398, 290.0)),
        };
        let json = plan.to_qgc_json().expect("writes");
        prop_assert_eq!(&PlanFile::from_qgc_json(&json).expect("reads"), &plan);
        let wpl = plan.to_wpl();
        prop_assert_eq!(&PlanFile::from_wpl(&wpl).expect("reads"), &plan);
    }

    #[test]
    fn arbitrary_text_never_panics(s in ".{0,400}") {
        let _ = PlanFile::parse(&s);
        let _ = PlanFile::from_wpl(&format!("QGC WPL 110\n{s}"));
    }
}
