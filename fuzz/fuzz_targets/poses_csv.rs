//! `poses.csv`: the row parser on every line, and `dataset::read_poses` on the whole file
//! (written to a temporary file: the reader takes a path). Never panics; a parsed row written
//! back with `PoseRow::to_row` parses again.

#![no_main]

use std::io::Write;

use dataset::PoseRow;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        for line in text.lines() {
            if let Ok(s) = PoseRow::parse_row(line) {
                let row = s.to_row();
                let again = PoseRow::parse_row(&row).expect("a written row parses");
                assert_eq!(again.file, s.file);
                assert_eq!(again.session, s.session);
            }
        }
    }
    let Ok(mut file) = tempfile::NamedTempFile::new() else {
        return;
    };
    if file.write_all(data).is_err() || file.flush().is_err() {
        return;
    }
    if let Ok(samples) = dataset::read_poses(file.path()) {
        let _ = dataset::coverage(&samples, 4.0, 0.5);
    }
});
