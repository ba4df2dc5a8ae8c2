//! Fuzz `Manifest::parse`: any bytes give a manifest or an error, never a panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use statedrive::model::manifest::Manifest;

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(m) = Manifest::parse(text) {
            // A manifest that parses must list a loadable set of parts.
            assert!(!m.parts().is_empty());
        }
    }
});
