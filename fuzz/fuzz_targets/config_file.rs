//! The configuration file: arbitrary text through `runtime::config::Config::load` (TOML parse +
//! validation; it takes a path, so the bytes go to a temporary file). Never panics; a loaded
//! configuration validates again. Built only with `--features heavy` (the root package).

#![no_main]

use std::io::Write;

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(mut file) = tempfile::NamedTempFile::new() else {
        return;
    };
    if file.write_all(data).is_err() || file.flush().is_err() {
        return;
    }
    if let Ok(config) = runtime::config::Config::load(Some(file.path())) {
        config
            .validate()
            .expect("a loaded configuration validates again");
    }
});
