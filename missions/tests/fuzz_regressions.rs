//! Inputs the `plan_files` fuzz target (fuzz/) found, kept as regression tests.

use missions::plan::PlanFile;

/// fuzz `plan_files`, crash-ff53371e: a WPL file's home altitude written to `.plan` and read
/// back came out one ULP different (serde_json parses floats with up to 1 ULP error unless its
/// `float_roundtrip` feature is on), so writing the plan again changed the file.
#[test]
fn wpl_home_altitude_survives_a_plan_round_trip() {
    let text = include_str!("data/fuzz_home_altitude.waypoints");
    let plan = PlanFile::parse(text).expect("the fuzz input parses");
    let json = plan.to_qgc_json().expect("writes as .plan");
    let back = PlanFile::from_qgc_json(&json).expect("reads back");
    assert_eq!(back.planned_home, plan.planned_home);
    assert_eq!(back.to_qgc_json().expect("writes again"), json);
}

/// fuzz `plan_files`, crash-71155506: a WPL home latitude of `33.7e771000` parsed as infinity,
/// which the `.plan` export wrote as `null` and could not read back. WPL coordinates must now
/// be finite; the error names the line and field.
#[test]
fn wpl_infinite_coordinate_is_an_error() {
    let text = include_str!("data/fuzz_infinite_home.waypoints");
    let err = PlanFile::parse(text).expect_err("an infinite latitude is refused");
    let message = err.to_string();
    assert!(message.contains("line 3, field 9"), "{message}");
    assert!(message.contains("a finite number"), "{message}");
}

/// fuzz `plan_files`, crash-dbdc344b: a WPL home altitude of 4.4e84 is finite as f64 but
/// infinite as the f32 the item holds, and exported as `null`. Now an error.
#[test]
fn wpl_altitude_past_f32_is_an_error() {
    let text = include_str!("data/fuzz_huge_home_altitude.waypoints");
    let err = PlanFile::parse(text).expect_err("an altitude past f32 is refused");
    let message = err.to_string();
    assert!(message.contains("line 3, field 11"), "{message}");
    assert!(message.contains("f32 range"), "{message}");
}

/// A WPL `DO_JUMP` past the end of the file is refused when read (it was read, and its .plan
/// export was then refused on reading; found by fuzz/plan_files).
#[test]
fn wpl_jump_past_the_end_survives_a_plan_round_trip() {
    let text = include_str!("data/fuzz_wpl_jump_past_end.waypoints");
    let err = PlanFile::parse(text).expect_err("a jump to a missing item is refused");
    assert!(err.to_string().contains("DO_JUMP to item"), "{err}");
    if let Ok(plan) = PlanFile::parse(text) {
        let json = plan.to_qgc_json().expect("writes as .plan");
        PlanFile::from_qgc_json(&json).expect("the written .plan reads back");
    }
}
