//! Fuzz the end-to-end schemes on classic and CAN FD layouts: any scheme,
//! any payload of any length, any counter; checking never panics, a frame
//! protected under a scheme verifies under it, and one flipped bit outside
//! its checksum never does.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use statedrive_can::database::Database;
use statedrive_can::e2e::{self, Protection, Scheme};
use statedrive_can::layout::MessageLayout;

/// One layout per checksum shape, classic and FD.
fn layouts() -> &'static [MessageLayout] {
    static L: OnceLock<Vec<MessageLayout>> = OnceLock::new();
    L.get_or_init(|| {
        let text = "VERSION \"\"\n\nNS_ :\n\nBS_:\n\nBU_: A\n\n\
            BO_ 416 BYTE: 8 A\n SG_ CHECKSUM : 0|8@1+ (1,0) [0|0] \"\" A\n SG_ COUNTER : 8|4@1+ (1,0) [0|0] \"\" A\n\
            BO_ 740 MOTOROLA: 5 A\n SG_ CHECKSUM : 39|8@0+ (1,0) [0|0] \"\" A\n SG_ COUNTER : 6|6@0+ (1,0) [0|0] \"\" A\n\
            BO_ 228 NIBBLE: 5 A\n SG_ CHECKSUM : 35|4@0+ (1,0) [0|0] \"\" A\n SG_ COUNTER : 37|2@0+ (1,0) [0|0] \"\" A\n\
            BO_ 2566869233 NIBBLE_EXT: 8 A\n SG_ CHECKSUM : 56|4@1+ (1,0) [0|0] \"\" A\n SG_ COUNTER : 60|2@1+ (1,0) [0|0] \"\" A\n\
            BO_ 80 WORD_FD: 64 A\n SG_ CHECKSUM : 0|16@1+ (1,0) [0|0] \"\" A\n SG_ COUNTER : 16|8@1+ (1,0) [0|0] \"\" A\n\
            BO_ 81 BYTE_FD: 24 A\n SG_ CHECKSUM : 8|8@1+ (1,0) [0|0] \"\" A\n SG_ COUNTER : 0|4@1+ (1,0) [0|0] \"\" A\n";
        Database::parse(text).unwrap().messages().to_vec()
    })
}

fuzz_target!(|data: &[u8]| {
    if data.len() < 4 {
        return;
    }
    let m = &layouts()[usize::from(data[0]) % layouts().len()];
    let scheme = Scheme::ALL[usize::from(data[1]) % Scheme::ALL.len()];
    let Ok(mut p) = Protection::new(m, scheme) else {
        return;
    };
    if scheme == Scheme::VwMqb && data[2] & 1 == 1 {
        p.magic = Some([data[3]; 16]);
    }
    let body = &data[4..];
    // Any length: a verdict or none, never a panic.
    let _ = e2e::checksum_ok(m, &p, body);
    let _ = e2e::counter(m, &p, body);
    let mut framed = vec![0u8; usize::from(m.dlc)];
    for (d, s) in framed.iter_mut().zip(body) {
        *d = *s;
    }
    e2e::protect(m, &p, &mut framed, data[2]);
    if p.checksum.is_some() {
        assert_eq!(e2e::checksum_ok(m, &p, &framed), Some(true));
        let cs: Vec<usize> = m.signals[p.checksum.unwrap()]
            .bit_positions(framed.len())
            .unwrap()
            .collect();
        let bit = usize::from(data[3]) % (8 * framed.len());
        if !cs.contains(&bit) {
            framed[bit / 8] ^= 1 << (bit % 8);
            assert_eq!(e2e::checksum_ok(m, &p, &framed), Some(false));
        }
    }
});
