//! Fuzz the candump line parser: any text is a frame or an error; a parsed
//! frame written back parses to the same frame.
#![no_main]

use libfuzzer_sys::fuzz_target;
use statedrive_can::candump::parse_line;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(frame) = parse_line(text) {
        let again = frame.to_string();
        let back = parse_line(&again).expect("a written line parses");
        assert_eq!(back.id, frame.id);
        assert_eq!(back.payload(), frame.payload());
        assert_eq!(back.timestamp_us(), frame.timestamp_us());
        assert_eq!(
            (back.extended, back.kind, back.len, back.fd, back.flags),
            (frame.extended, frame.kind, frame.len, frame.fd, frame.flags)
        );
        // Only a data frame is decoded as data.
        assert_eq!(
            frame.data_frame().is_some(),
            frame.kind == statedrive_can::candump::FrameKind::Data
        );
    }
});
