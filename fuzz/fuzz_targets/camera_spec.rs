//! Fuzz `CameraSpec::parse` (a `--camera` spec: `raw:FILE:WxH@FPS`,
//! `png:DIR@FPS`, `episode:DIR`, ...): any text is a spec or an error, never
//! a panic, and nothing is opened.
#![no_main]

use libfuzzer_sys::fuzz_target;
use statedrive::io::camera::CameraSpec;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let _ = CameraSpec::parse(text);
});
