//! `.plan` JSON and QGC WPL text. Never panics; a file that parses and validates writes back
//! as `.plan` to text that reads back to the same `.plan` (`to_qgc_json` may refuse a fence that
//! does not validate: documented), and writes as WPL.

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
    if plan.validate().is_err() {
        let _ = plan.to_qgc_json();
        let _ = plan.to_wpl();
        return;
    }
    let json = plan.to_qgc_json().expect("a valid plan writes as .plan");
    let back = PlanFile::from_qgc_json(&json).expect("a written .plan reads back");
    assert_eq!(
        back.to_qgc_json().expect("writes again"),
        json,
        "a .plan round trip changed the plan"
    );
    let _ = plan.to_wpl();
});
