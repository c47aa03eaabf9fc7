//! Model files: arbitrary bytes as a safetensors model file (header, metadata, tensors) through
//! `vision::load`, which takes a path, so the bytes go to a temporary file. Never panics.
//! Built only with `--features heavy` (Candle).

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
    let _ = vision::load(file.path(), &candle_core::Device::Cpu);
});
