//! `FrameDecoder`: arbitrary bytes in arbitrary chunks. Never panics, stays within its buffer
//! limit, every frame it yields is at most `MAX_FRAME_LEN`, and a decoded message re-encoded and
//! decoded again is the same message (compared as wire bytes, so NaN fields compare equal).

#![no_main]

use libfuzzer_sys::fuzz_target;
use link::frame::{FrameDecoder, MAX_BUFFERED, MAX_FRAME_LEN, RawFrame, encode};

fuzz_target!(|data: &[u8]| {
    // First byte: chunk size pattern; the rest: the byte stream.
    let Some((&pattern, mut stream)) = data.split_first() else {
        return;
    };
    let mut decoder = FrameDecoder::new();
    let mut chunk = usize::from(pattern % 64) + 1;
    while !stream.is_empty() {
        let n = chunk.min(stream.len());
        let (head, rest) = stream.split_at(n);
        stream = rest;
        decoder.push(head);
        assert!(
            decoder.buffered() <= MAX_BUFFERED,
            "decoder holds {} bytes",
            decoder.buffered()
        );
        while let Some(frame) = decoder.next_frame() {
            check(&frame);
        }
        // Vary the chunking: 1..=64 bytes, changing every chunk.
        chunk = (chunk * 7 + usize::from(pattern)) % 64 + 1;
    }
});

fn check(frame: &RawFrame) {
    assert!(
        frame.bytes.len() <= MAX_FRAME_LEN,
        "frame of {} bytes",
        frame.bytes.len()
    );
    // Header fields parse the same from the bytes alone.
    let reparsed = RawFrame::from_bytes(frame.bytes.clone()).expect("a yielded frame re-parses");
    assert_eq!(&reparsed, frame);
    let _ = frame.target();
    let Ok((header, message)) = frame.decode() else {
        return;
    };
    let wire = encode(header, &message);
    let mut again = FrameDecoder::new();
    again.push(&wire);
    let frame2 = again
        .next_frame()
        .expect("an encoded message decodes as a frame");
    assert!(again.next_frame().is_none(), "one message gave two frames");
    let (header2, message2) = frame2.decode().expect("an encoded message decodes");
    assert_eq!(header.system_id, header2.system_id);
    assert_eq!(header.component_id, header2.component_id);
    assert_eq!(
        wire,
        encode(header2, &message2),
        "re-encoding changed the message"
    );
}
