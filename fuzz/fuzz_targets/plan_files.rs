//! `.plan` JSON and QGC WPL text. Never panics; a file that parses writes as WPL, and as `.plan`
//! to text that reads back to the same `.plan` (`to_qgc_json` may refuse a fence that is not
//! whole polygons and circles, as documented, but only for a plan that does not validate).

#![no_main]

use libfuzzer_sys::fuzz_target;
use missions::plan::PlanFile;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    // Both readers on every input, plus the dispatching one.
    let _ = PlanFile::from_wpl(text);
    let _ = PlanFile::from_qgc_json(text);
    let Ok(plan) = PlanFile::parse(text) else {
        return;
    };
    let valid = plan.validate().is_ok();
    let _ = plan.to_wpl();
    let json = match plan.to_qgc_json() {
        Ok(json) => json,
        Err(e) => {
            assert!(!valid, "a valid plan does not write as .plan: {e}");
            return;
        }
    };
    let back = PlanFile::from_qgc_json(&json).expect("a written .plan reads back");
    assert_eq!(
        back.to_qgc_json().expect("writes again"),
        json,
        "a .plan round trip changed the plan"
    );
});
